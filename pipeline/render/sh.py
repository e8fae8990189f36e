"""Real spherical harmonics up to degree 4, with gsplat's basis order, signs and constants.

gsplat evaluates SH with Sloan's "Efficient Spherical Harmonic Evaluation" (JCGT 2013) and then adds 0.5
and clamps at 0 (to match the Inria CUDA code). Both backends must agree on every constant, so they live
here once.
"""

from __future__ import annotations

import torch
from torch import Tensor

MAX_SH_DEGREE = 4

# Normalisation constants of the real SH bases, as in gsplat/cuda/csrc/SphericalHarmonicsCUDA.cu.
_C0 = 0.2820947917738781
_C1 = 0.48860251190292


def num_sh_bases(degree: int) -> int:
    """(degree + 1)^2 coefficients per colour channel."""
    return (degree + 1) ** 2


def sh_bases(degree: int, dirs: Tensor) -> Tensor:
    """SH bases at directions `dirs` [..., 3] (need not be unit) -> [..., (degree+1)^2].

    Directions are normalised first, as gsplat does for degree >= 1 (degree 0 ignores them).
    """
    if not 0 <= degree <= MAX_SH_DEGREE:
        raise ValueError(f"sh_degree must be in [0, {MAX_SH_DEGREE}], got {degree}")
    out = [torch.full_like(dirs[..., 0], _C0)]
    if degree == 0:
        return torch.stack(out, dim=-1)
    d = dirs / dirs.norm(dim=-1, keepdim=True)  # [..., 3]
    x, y, z = d.unbind(-1)
    out += [-_C1 * y, _C1 * z, -_C1 * x]
    if degree >= 2:
        z2 = z * z
        t0 = -1.092548430592079 * z
        c1 = x * x - y * y
        s1 = 2.0 * x * y
        p6 = 0.9461746957575601 * z2 - 0.3153915652525201
        out += [0.5462742152960395 * s1, t0 * y, p6, t0 * x, 0.5462742152960395 * c1]
        if degree >= 3:
            t0c = -2.285228997322329 * z2 + 0.4570457994644658
            t1b = 1.445305721320277 * z
            c2 = x * c1 - y * s1
            s2 = x * s1 + y * c1
            p12 = z * (1.865881662950577 * z2 - 1.119528997770346)
            out += [
                -0.5900435899266435 * s2,  # 9
                t1b * s1,  # 10
                t0c * y,  # 11
                p12,  # 12
                t0c * x,  # 13
                t1b * c1,  # 14
                -0.5900435899266435 * c2,  # 15
            ]
            if degree >= 4:
                t0d = z * (-4.683325804901025 * z2 + 2.007139630671868)
                t1c = 3.31161143515146 * z2 - 0.47308734787878
                t2b = -1.770130769779931 * z
                c3 = x * c2 - y * s2
                s3 = x * s2 + y * c2
                p20 = 1.984313483298443 * z * p12 - 1.006230589874905 * p6
                out += [
                    0.6258357354491763 * s3,  # 16
                    t2b * s2,  # 17
                    t1c * s1,  # 18
                    t0d * y,  # 19
                    p20,  # 20
                    t0d * x,  # 21
                    t1c * c1,  # 22
                    t2b * c2,  # 23
                    0.6258357354491763 * c3,  # 24
                ]
    return torch.stack(out, dim=-1)


def eval_sh(degree: int, dirs: Tensor, coeffs: Tensor) -> Tensor:
    """Raw SH colour: sum_k basis_k(dirs) * coeffs[..., k, :]. dirs [..., 3], coeffs [..., K, 3] -> [..., 3].

    Only the first (degree+1)^2 of the K coefficients are used (gsplat allows K to be larger).
    """
    n = num_sh_bases(degree)
    if coeffs.shape[-2] < n:
        raise ValueError(f"sh_degree={degree} needs {n} SH coefficients, colors has {coeffs.shape[-2]}")
    bases = sh_bases(degree, dirs)  # [..., n]
    return (bases[..., :, None] * coeffs[..., :n, :]).sum(dim=-2)  # [..., 3]


def sh_to_rgb(degree: int, means: Tensor, coeffs: Tensor, viewmats: Tensor, valid: Tensor) -> Tensor:
    """Per-camera RGB of each Gaussian as gsplat computes it: clamp_min(SH(mean - campos) + 0.5, 0).

    means [N, 3], coeffs [N, K, 3], viewmats [C, 4, 4] (world-to-camera), valid [C, N] bool -> [C, N, 3].
    Like gsplat's `masks=radii > 0`, culled Gaussians get raw SH 0 (so colour 0.5) and no gradient; this
    also keeps a Gaussian sitting exactly on a camera centre from putting NaN into the gradients.
    """
    campos = torch.linalg.inv(viewmats)[:, :3, 3]  # [C, 3]
    dirs = means[None, :, :] - campos[:, None, :]  # [C, N, 3]
    dirs = torch.where(valid[..., None], dirs, torch.ones_like(dirs))  # [C, N, 3]
    n = num_sh_bases(degree)
    rgb = eval_sh(degree, dirs, coeffs[None, :, :n, :].expand(dirs.shape[0], -1, -1, -1))  # [C, N, 3]
    rgb = torch.where(valid[..., None], rgb, torch.zeros_like(rgb))  # [C, N, 3]
    return torch.clamp_min(rgb + 0.5, 0.0)
