"""OpenGaFF pipeline library: everything the stages share (no stage logic lives here)."""

import os as _os
import sys as _sys

__version__ = "0.1.0"


def _pin_cpu_kernels() -> None:
    """On an x86 CPU with AVX2, use the AVX2 kernels of OpenBLAS (numpy) and of ATen (torch) even where AVX-512 exists.

    Both pick their kernels per CPU when they load, and their AVX-512 ones sum in another order. On an AVX-512
    machine (Zen 4) that changed `codebook.zarr` (OpenBLAS) and stage 1's arrays against the committed dvc.lock,
    made on an AVX2 machine; pinned, every output agreed byte for byte (README, "Reproducible installs"). Set
    before numpy or torch is imported (the `opengaff` command imports this package first). A value the user set
    wins; CPUs without AVX2 keep the libraries' own choice."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            flags = next((line.split(":", 1)[1].split() for line in f if line.startswith("flags")), [])
    except OSError:  # not Linux
        return
    if "avx2" not in flags or "fma" not in flags:
        return
    if "numpy" not in _sys.modules:
        _os.environ.setdefault("OPENBLAS_CORETYPE", "Haswell")
    if "torch" not in _sys.modules:
        _os.environ.setdefault("ATEN_CPU_CAPABILITY", "avx2")


_pin_cpu_kernels()

# Triton reads TRITON_INTERPRET once, when it is first imported (torchvision imports it), and its own helpers
# (tl.sum's combine function, ...) are fixed then. Without CUDA the fused rasterizer's kernels run only in the
# interpreter, so the switch is set here, before any module of ours or theirs imports triton.
TRITON_SET_LATE = False  # True: triton was imported before the switch (the fused backend refuses CPU tensors)
if "TRITON_INTERPRET" not in _os.environ:
    import torch as _torch

    if not _torch.cuda.is_available():
        TRITON_SET_LATE = "triton" in _sys.modules
        _os.environ["TRITON_INTERPRET"] = "1"
