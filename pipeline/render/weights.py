"""Per-Gaussian blending weights summed over pixels: which Gaussians draw where (ceiling labels, semantic support).

render(p) = sum_i w_i(p) c_i is linear in the per-Gaussian colours c, so d/dc_ik of sum_p <render(p), y(p)> is
sum_p w_i(p) y_k(p): one backward pass per view through either rasterizer gives every Gaussian's weight on the
pixels of each class exactly, without a rasterizer that reports per-pixel Gaussian lists.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import Tensor

from pipeline.render import rasterize


def blend_votes(gaussians: Mapping[str, Tensor], opacities: Tensor, Ks: Tensor, w2c: Tensor,
                class_maps: Sequence[Tensor], n_classes: int, width: int, height: int) -> Tensor:
    """Per-Gaussian blending weight per class, summed over views -> float32 [N, n_classes].

    opacities [N] in [0, 1] (appearance or semantic); Ks [V, 3, 3], w2c [V, 4, 4]; class_maps: V int64 [H, W]
    maps with values in [0, n_classes) or -1 (pixel ignored).
    """
    g = gaussians
    n = g["means"].shape[0]
    votes = torch.zeros(n, n_classes, dtype=torch.float32, device=g["means"].device)  # [N, C]
    means, quats, scales = g["means"].detach(), g["quats"].detach(), torch.exp(g["scales"].detach())
    opa = opacities.detach()
    for v, cls in enumerate(class_maps):
        cls = cls.to(means.device).long()  # [H, W]
        valid = cls >= 0
        if not bool(valid.any()):
            continue
        with torch.enable_grad():
            c = torch.zeros(n, n_classes, dtype=torch.float32, device=means.device, requires_grad=True)  # [N, C]
            img, _, _ = rasterize(means, quats, scales, opa, c, w2c[v:v + 1], Ks[v:v + 1], width, height,
                                  backgrounds=c.new_zeros(1, n_classes))  # [1, H, W, C]
            picked = img[0].gather(-1, cls.clamp_min(0)[..., None])[..., 0]  # [H, W]
            (grad,) = torch.autograd.grad((picked * valid).sum(), c)
        votes += grad
    return votes
