"""`import pipeline` pins the AVX2 kernels of OpenBLAS and ATen on AVX2 CPUs (one dvc.lock across x86 machines)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CODE = ("import pipeline, os, json, numpy, torch, threadpoolctl; "
        "blas = [i['architecture'] for i in threadpoolctl.threadpool_info() if i.get('internal_api') == 'openblas']; "
        "print(json.dumps([os.environ.get('OPENBLAS_CORETYPE'), torch.backends.cpu.get_cpu_capability(), blas]))")


def _has_avx2() -> bool:
    try:
        return any(ln.startswith("flags") and " avx2 " in ln + " " and " fma " in ln for ln in open("/proc/cpuinfo"))
    except OSError:
        return False


def _run(env: dict) -> list:
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_CORETYPE", "ATEN_CPU_CAPABILITY")} | env
    r = subprocess.run([sys.executable, "-c", CODE], cwd=ROOT, env=env | {"PYTHONPATH": str(ROOT)},
                       capture_output=True, text=True, check=True)
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not _has_avx2(), reason="the pin applies to x86 CPUs with AVX2")
def test_import_pins_avx2_kernels_before_numpy_and_torch_load():
    coretype, aten, blas = _run({})
    assert coretype == "Haswell" and aten == "AVX2"
    assert blas and all(a == "Haswell" for a in blas)  # numpy's OpenBLAS really loaded the Haswell kernels


@pytest.mark.skipif(not _has_avx2(), reason="the pin applies to x86 CPUs with AVX2")
def test_a_value_the_user_set_wins():
    coretype, aten, blas = _run({"OPENBLAS_CORETYPE": "Sandybridge", "ATEN_CPU_CAPABILITY": "default"})
    assert coretype == "Sandybridge" and aten == "DEFAULT" and all(a == "Sandybridge" for a in blas)
