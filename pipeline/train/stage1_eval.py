"""Stage-1 evaluation: PSNR/SSIM of the appearance and the LD cosine of the field on the held-out views."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import Tensor

from pipeline.models.field import GaussianFeatureField
from pipeline.render.scene import gaussian_ld_features, render_ld_levels, render_rgb
from pipeline.train.losses import psnr, ssim_metric


@torch.no_grad()
def evaluate_views(gaussians: Mapping[str, Tensor], field: GaussianFeatureField, images: Tensor, Ks: Tensor,
                   w2c: Tensor, ld_index: Tensor, codes: Tensor, views: np.ndarray, levels: Sequence[str], *,
                   near_plane: float = 0.01, far_plane: float = 1e10, backend: str = "auto",
                   bf16: bool = False, semantic_opacity: bool = True) -> dict[str, float]:
    """Eval metrics over `views`: mean per-view PSNR and SSIM ("valid" windows, as torchmetrics), and the LD
    cosine on pixels with a mask, pooled over all eval pixels, per level (`ld_cos_<level>`) and their mean
    over the levels that have any mask (`ld_cos`). The codes m_i are computed once and each view's levels are one
    raster call (`render_ld_levels`: the same maps as `render_ld` per level)."""
    H, W = images.shape[1:3]
    ps, ss = [], []
    cos_sum = [0.0] * len(levels)
    cos_n = [0] * len(levels)
    m = gaussian_ld_features(gaussians, field, bf16=bf16)  # [N, L, d]: once, not per view and level
    for v in views.tolist():
        sl = slice(v, v + 1)
        gt = images[sl].float() / 255.0  # [1, H, W, 3]
        img, _ = render_rgb(gaussians, Ks[sl], w2c[sl], W, H, near_plane=near_plane, far_plane=far_plane,
                            backend=backend)
        img = img.clamp(0, 1)
        ps.append(psnr(img, gt).item())
        ss.append(ssim_metric(img, gt).item())
        idx_v = ld_index[v].long()  # [L, H, W]
        if not bool((idx_v >= 0).any()):
            continue
        maps = render_ld_levels(gaussians, m, Ks[sl], w2c[sl], W, H, near_plane=near_plane, far_plane=far_plane,
                                backend=backend, semantic_opacity=semantic_opacity)[0]  # [L, H, W, d]
        for li in range(len(levels)):
            idx = idx_v[li]  # [H, W]
            valid = idx >= 0
            if not bool(valid.any()):
                continue
            pred = maps[li]  # [H, W, d]
            cos = torch.nn.functional.cosine_similarity(pred[valid], codes[idx[valid]], dim=-1, eps=1e-8)
            cos_sum[li] += float(cos.sum())
            cos_n[li] += int(valid.sum())
    out = {"psnr": float(np.mean(ps)) if ps else float("nan"), "ssim": float(np.mean(ss)) if ss else float("nan"),
           "n_views": float(len(views))}
    per = []
    for li, name in enumerate(levels):
        c = cos_sum[li] / cos_n[li] if cos_n[li] else float("nan")
        out[f"ld_cos_{name}"] = c
        if cos_n[li]:
            per.append(c)
    out["ld_cos"] = float(np.mean(per)) if per else float("nan")
    return out
