"""Slow, obvious dense rasterizer: the test oracle for the tiled torch backend.

No tiles and no custom backward: for each camera, every pixel meets every valid Gaussian, one Gaussian at
a time in depth order (stable, ties by index), with gsplat's rules written out step by step. Autograd
differentiates it. Use it for scenes of at most a few hundred Gaussians and small images.
"""

from __future__ import annotations

import torch
from torch import Tensor

from pipeline.render.inputs import check_inputs, per_camera_colors
from pipeline.render.projection import ALPHA_THRESHOLD, project_gaussians

MAX_ALPHA = 0.999
T_EPS = 1e-4


def rasterize_reference(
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
    sh_degree: int | None = None,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    radius_clip: float = 0.0,
    backgrounds: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Same arguments as `rasterize`; returns (colours [C, H, W, D], alphas [C, H, W, 1], radii [C, N, 2])."""
    check_inputs(means, quats, scales, opacities, colors, viewmats, Ks, width, height, sh_degree, backgrounds)
    proj = project_gaussians(
        means, quats, scales, opacities, viewmats, Ks, width, height,
        eps2d=eps2d, near_plane=near_plane, far_plane=far_plane, radius_clip=radius_clip,
    )  # fmt: skip
    valid = proj.valid  # [C, N]
    cols = per_camera_colors(means, colors, viewmats, sh_degree, valid)  # [C, N, D]
    C, D = viewmats.shape[0], cols.shape[-1]
    ys, xs = torch.meshgrid(
        torch.arange(height, dtype=means.dtype, device=means.device) + 0.5,
        torch.arange(width, dtype=means.dtype, device=means.device) + 0.5,
        indexing="ij",
    )  # [H, W] pixel centres
    images, alphas = [], []
    for c in range(C):
        ids = torch.nonzero(valid[c]).flatten()
        ids = ids[torch.sort(proj.depths[c, ids], stable=True).indices]  # front to back
        T = torch.ones(height, width, dtype=means.dtype, device=means.device)
        out = torch.zeros(height, width, D, dtype=means.dtype, device=means.device)
        done = torch.zeros(height, width, dtype=torch.bool, device=means.device)
        for g in ids.tolist():
            mx, my = proj.means2d[c, g, 0], proj.means2d[c, g, 1]
            a, b, cc = proj.conics[c, g, 0], proj.conics[c, g, 1], proj.conics[c, g, 2]
            dx, dy = mx - xs, my - ys  # [H, W]
            sigma = 0.5 * (a * dx * dx + cc * dy * dy) + b * dx * dy
            alpha = torch.clamp_max(opacities[g] * torch.exp(-sigma), MAX_ALPHA)
            skip = done | (sigma < 0) | (alpha < ALPHA_THRESHOLD)
            next_T = T * (1.0 - alpha)
            stop = ~skip & (next_T <= T_EPS)
            done = done | stop
            draw = ~skip & ~stop
            out = out + torch.where(draw, alpha * T, torch.zeros_like(T))[..., None] * cols[c, g]
            T = torch.where(draw, next_T, T)
        if backgrounds is not None:
            out = out + T[..., None] * backgrounds[c]
        images.append(out)
        alphas.append((1.0 - T)[..., None])
    return torch.stack(images), torch.stack(alphas), proj.radii
