"""One `rasterize()` with gsplat's signature and three backends: gsplat (CUDA), our own PyTorch (anywhere), and our
fused Triton kernel (render/fused.py: CUDA, or CPU tensors through Triton's interpreter).

backend="auto" picks gsplat for CUDA tensors and torch otherwise; "torch" also runs on CUDA (the GPU
tests use it as the reference gsplat is compared with). Both follow gsplat 1.5.3's classic pinhole
semantics; `info` has what gsplat's DefaultStrategy reads ("means2d" [C, N, 2] with .grad after
backward once retain_grad() was called, "radii" int32 [C, N, 2], "width", "height", "n_cameras",
"gaussian_ids" None).

Joint (two-opacity) rendering: pass sem_opacities [N] and sem_colors [N, d] (the LD codes, black background) and
info also carries "sem_render" [C, H, W, d] and "sem_alphas" [C, H, W, 1]. backend="fused" composites both in one
pass over one tile sort; "gsplat" and "torch" make a second call with the semantic opacity (info["sem_info"]).
"""

from __future__ import annotations

from typing import Literal

from torch import Tensor

from pipeline.core.errors import ParamError
from pipeline.render.inputs import check_inputs, per_camera_colors
from pipeline.render.projection import project_gaussians

RenderBackend = Literal["auto", "gsplat", "torch", "fused"]

__all__ = ["RenderBackend", "footprint_mask", "rasterize"]


def rasterize(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4] wxyz, any norm
    scales: Tensor,  # [N, 3] activated (> 0)
    opacities: Tensor,  # [N] in [0, 1]
    colors: Tensor,  # [N, D], or SH coefficients [N, K, 3] when sh_degree is not None
    viewmats: Tensor,  # [C, 4, 4] world-to-camera
    Ks: Tensor,  # [C, 3, 3]
    width: int,
    height: int,
    *,
    sh_degree: int | None = None,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    radius_clip: float = 0.0,
    backgrounds: Tensor | None = None,  # [C, D]
    backend: RenderBackend = "auto",
    absgrad: bool = False,
    sem_opacities: Tensor | None = None,  # [N] semantic opacity (joint rendering)
    sem_colors: Tensor | None = None,  # [N, d] LD codes composited with sem_opacities
) -> tuple[Tensor, Tensor, dict]:
    """Render C views -> (colours [C, H, W, D], alphas [C, H, W, 1], info dict as gsplat's, not packed)."""
    if backend not in ("auto", "gsplat", "torch", "fused"):
        raise ParamError(f"render backend must be 'auto', 'gsplat', 'torch' or 'fused', got {backend!r}")
    check_inputs(means, quats, scales, opacities, colors, viewmats, Ks, width, height, sh_degree, backgrounds)
    chosen = ("gsplat" if means.is_cuda else "torch") if backend == "auto" else backend
    if (sem_opacities is None) != (sem_colors is None):
        raise ValueError("rasterize: sem_opacities and sem_colors come together")
    if sem_colors is not None:
        N = means.shape[0]
        if tuple(sem_opacities.shape) != (N,) or sem_colors.dim() != 2 or sem_colors.shape[0] != N:
            raise ValueError(f"rasterize: sem_opacities must be [{N}] and sem_colors [{N}, d], got "
                             f"{tuple(sem_opacities.shape)}, {tuple(sem_colors.shape)}")
        if chosen != "fused":  # two passes, each culled by its own opacity
            kw = dict(near_plane=near_plane, far_plane=far_plane, eps2d=eps2d, radius_clip=radius_clip)
            render, alphas, info = rasterize(means, quats, scales, opacities, colors, viewmats, Ks, width, height,
                                             sh_degree=sh_degree, backgrounds=backgrounds, backend=chosen,
                                             absgrad=absgrad, **kw)
            sem, sem_alpha, sem_info = rasterize(means, quats, scales, sem_opacities, sem_colors, viewmats, Ks,
                                                 width, height, backend=chosen,
                                                 backgrounds=sem_colors.new_zeros(viewmats.shape[0], sem_colors.shape[1]),
                                                 **kw)
            info.update(sem_render=sem, sem_alphas=sem_alpha, sem_info=sem_info)
            return render, alphas, info
    if chosen == "fused":
        if absgrad:
            raise ParamError("render backend 'fused' has no absgrad yet; use 'gsplat' or 'torch'")
        from pipeline.render.fused import rasterize_fused

        return rasterize_fused(
            means, quats, scales, opacities, colors, viewmats, Ks, width, height,
            sem_opacities=sem_opacities, sem_colors=sem_colors, sh_degree=sh_degree, near_plane=near_plane,
            far_plane=far_plane, eps2d=eps2d, radius_clip=radius_clip, backgrounds=backgrounds,
        )  # fmt: skip
    if chosen == "gsplat" and means.shape[0] > 0:
        from pipeline.render.gsplat_backend import rasterize_gsplat

        return rasterize_gsplat(
            means, quats, scales, opacities, colors, viewmats, Ks, width, height,
            sh_degree=sh_degree, near_plane=near_plane, far_plane=far_plane, eps2d=eps2d,
            radius_clip=radius_clip, backgrounds=backgrounds, absgrad=absgrad,
        )  # fmt: skip
    if chosen == "gsplat" and not means.is_cuda:
        raise ParamError("render backend 'gsplat' needs CUDA tensors (gsplat has no CPU path); use 'torch' or 'auto'")
    # torch backend (also the N = 0 case of gsplat, which has nothing to launch)
    from pipeline.render.torch_backend import rasterize_torch

    proj = project_gaussians(
        means, quats, scales, opacities, viewmats, Ks, width, height,
        eps2d=eps2d, near_plane=near_plane, far_plane=far_plane, radius_clip=radius_clip,
    )  # fmt: skip
    cols = per_camera_colors(means, colors, viewmats, sh_degree, proj.valid)  # [C, N, D]
    return rasterize_torch(
        means, quats, scales, opacities, cols, viewmats, Ks, width, height,
        near_plane=near_plane, far_plane=far_plane, eps2d=eps2d, radius_clip=radius_clip,
        backgrounds=backgrounds, absgrad=absgrad, proj=proj,
    )  # fmt: skip


def footprint_mask(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4]
    scales: Tensor,  # [N, 3] activated
    viewmats: Tensor,  # [C, 4, 4]
    Ks: Tensor,  # [C, 3, 3]
    width: int,
    height: int,
    *,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    backend: RenderBackend = "auto",
) -> Tensor:
    """Gaussians that `rasterize` could draw in at least one of these views with ANY opacity <= 1 -> bool [N].

    Why: per-Gaussian work whose only consumer is one rasterization (the feature field before the LD render)
    need only run on this set. Every opacity-dependent cull of gsplat's projection (alpha < 1/255, the
    opacity-tightened 3-sigma box) only removes Gaussians, so projecting as if every opacity were 1 gives a
    superset of the Gaussians any real opacity draws: results are unchanged, only the work shrinks."""
    import torch

    chosen = ("gsplat" if means.is_cuda else "torch") if backend == "auto" else backend
    with torch.no_grad():
        if chosen == "gsplat" and means.shape[0] > 0:
            from gsplat import fully_fused_projection  # lazy, CUDA only (see gsplat_backend)

            radii = fully_fused_projection(means, None, quats, scales, viewmats, Ks, int(width), int(height),
                                           eps2d=eps2d, near_plane=near_plane, far_plane=far_plane,
                                           packed=False)[0]  # [C, N, 2], no opacity: the widest box
        else:
            radii = project_gaussians(means, quats, scales, means.new_ones(means.shape[0]), viewmats, Ks, width,
                                      height, eps2d=eps2d, near_plane=near_plane, far_plane=far_plane,
                                      radius_clip=0.0).radii  # [C, N, 2]
        return (radii > 0).all(-1).any(0)  # [N]
