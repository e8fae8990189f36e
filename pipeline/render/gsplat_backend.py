"""gsplat 1.5.3 CUDA backend. gsplat is imported here only, lazily, and only for CUDA tensors.

gsplat has no CPU path: its first call without a GPU dies inside the JIT build of its extension. So this
module refuses CPU tensors before importing it. We call `gsplat.rasterization` with packed=False, so the
info carries dense [C, N, ...] fields and gaussian_ids=None, the same layout as the torch backend.
"""

from __future__ import annotations

import torch
from torch import Tensor

from pipeline.core.errors import ParamError


def rasterize_gsplat(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    *,
    sh_degree: int | None,
    near_plane: float,
    far_plane: float,
    eps2d: float,
    radius_clip: float,
    backgrounds: Tensor | None,
    absgrad: bool,
) -> tuple[Tensor, Tensor, dict]:
    """gsplat.rasterization in classic pinhole mode, not packed."""
    if not means.is_cuda:
        raise ParamError("render backend 'gsplat' needs CUDA tensors (gsplat has no CPU path); use 'torch' or 'auto'")
    if means.dtype != torch.float32:
        raise ValueError(f"render backend 'gsplat' supports float32 only, got {means.dtype}")
    from gsplat import rasterization  # lazy: importing/compiling gsplat only where a GPU exists

    return rasterization(
        means,
        quats,
        scales,
        opacities,
        colors,
        viewmats,
        Ks,
        int(width),
        int(height),
        near_plane=near_plane,
        far_plane=far_plane,
        radius_clip=radius_clip,
        eps2d=eps2d,
        sh_degree=sh_degree,
        packed=False,
        backgrounds=backgrounds,
        absgrad=absgrad,
        rasterize_mode="classic",
        camera_model="pinhole",
    )
