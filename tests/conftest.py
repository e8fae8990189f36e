"""Shared fixtures. Tests never reach a model hub and never use a GPU unless marked `gpu`."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("OPENGAFF_PLAIN_PROGRESS", "1")
os.environ.setdefault("DVC_NO_ANALYTICS", "1")

# first of all our imports: pipeline/__init__ sets TRITON_INTERPRET before anything imports triton (open_clip and
# segment_anything import torchvision, which imports triton), so the fused rasterizer's kernels run in the
# interpreter in every test module, whatever the collection order
import pipeline  # noqa: E402,F401
import pytest  # noqa: E402
import torch

# The small ops of the CPU rasterizer and the tiny test models lose more to thread hand-offs than they gain on a
# 2-core machine (measured: a 300-iteration stage-1 test took 6.8 s with 1 thread, 198 s with 2 under load).
torch.set_num_threads(1)


def pytest_collection_modifyitems(config, items):
    try:
        import torch

        has_cuda = torch.cuda.is_available()
    except Exception:
        has_cuda = False
    if has_cuda:
        return
    skip = pytest.mark.skip(reason="needs CUDA (run on the device machine)")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)


@pytest.fixture()
def opengaff(capsys):
    """`opengaff ARGS` in this process, as pipeline.cli.main runs it: -> (exit code, stdout, stderr)."""
    from pipeline.cli import main

    def run(*args: object) -> tuple[int, str, str]:
        with pytest.raises(SystemExit) as e:
            main([str(a) for a in args])
        out = capsys.readouterr()
        return e.value.code, out.out, out.err

    return run
