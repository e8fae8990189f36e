"""Stage-1 losses and image metrics. Images are channel-last [B, H, W, C] floats (as the renderer returns them).

SSIM is the Wang et al. / 3DGS form: an 11x11 Gaussian window with sigma 1.5, C1 = 0.01^2, C2 = 0.03^2 (data
range 1), per-pixel SSIM averaged over pixels and channels.
  padding="same": 3DGS's training loss (zero padding of window//2, every pixel counted);
  padding="valid": only windows fully inside the image (what torchmetrics/skimage report) -- used for metrics.
All functions return 0-d tensors and never sync with the host.

SSIM as a metric (`ssim_metric`) is computed in float64: the variances come from E[x^2] - mu^2, and on CUDA
cuDNN may run float32 convolutions in TF32 (PyTorch's default), whose ~5e-4 relative error in E[x^2] is of the
order of C2 = 9e-4 in flat regions. In float32 on the H100 the LERF-sized synthetic scene's eval SSIM came out as
1.008 (bench/results/2026-12-13b-h100/gpu_run_2_stage1.log), which SSIM can never be.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
import torch.nn.functional as F

Padding = Literal["same", "valid"]


def l1_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return (pred - target).abs().mean()


def gaussian_window(size: int = 11, sigma: float = 1.5, dtype: torch.dtype = torch.float32,
                    device: torch.device | str = "cpu") -> torch.Tensor:
    """Normalised 1-D Gaussian taps [size] (3DGS `gaussian()`)."""
    x = torch.arange(size, dtype=torch.float64) - size // 2
    g = torch.exp(-(x ** 2) / (2.0 * sigma ** 2))
    return (g / g.sum()).to(dtype=dtype, device=device)


def ssim_map(pred: torch.Tensor, target: torch.Tensor, window_size: int = 11, sigma: float = 1.5,
             padding: Padding = "same") -> torch.Tensor:
    """Per-pixel SSIM [B, H', W', C] (H' = H for "same", H - window + 1 for "valid")."""
    B, H, W, C = pred.shape
    x = pred.permute(0, 3, 1, 2).reshape(B * C, 1, H, W)  # [BC, 1, H, W]
    y = target.permute(0, 3, 1, 2).reshape(B * C, 1, H, W)
    g = gaussian_window(window_size, sigma, pred.dtype, pred.device)
    pad = window_size // 2 if padding == "same" else 0

    def blur(z: torch.Tensor) -> torch.Tensor:  # separable Gaussian: rows then columns
        z = F.conv2d(z, g.view(1, 1, 1, -1), padding=(0, pad))
        return F.conv2d(z, g.view(1, 1, -1, 1), padding=(pad, 0))

    stats = blur(torch.cat([x, y, x * x, y * y, x * y], dim=0))  # [5BC, 1, H', W']
    mu_x, mu_y, exx, eyy, exy = stats.chunk(5, dim=0)
    s_xx, s_yy, s_xy = exx - mu_x ** 2, eyy - mu_y ** 2, exy - mu_x * mu_y
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    s = ((2 * mu_x * mu_y + c1) * (2 * s_xy + c2)) / ((mu_x ** 2 + mu_y ** 2 + c1) * (s_xx + s_yy + c2))
    Hs, Ws = s.shape[-2:]
    return s.view(B, C, Hs, Ws).permute(0, 2, 3, 1)  # [B, H', W', C]


def ssim(pred: torch.Tensor, target: torch.Tensor, padding: Padding = "same") -> torch.Tensor:
    """Mean SSIM (1 for identical images)."""
    return ssim_map(pred, target, padding=padding).mean()


def ssim_metric(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean SSIM over "valid" windows, in float64 (see the module docstring: float32 statistics can exceed 1)."""
    return ssim(pred.double(), target.double(), padding="valid")


def photometric_loss(pred: torch.Tensor, target: torch.Tensor, ssim_lambda: float = 0.2) -> torch.Tensor:
    """3DGS L_pho = (1 - lambda) * L1 + lambda * D-SSIM, D-SSIM = 1 - SSIM (paper: 0.8 L1 + 0.2 D-SSIM)."""
    return (1.0 - ssim_lambda) * l1_loss(pred, target) + ssim_lambda * (1.0 - ssim(pred, target, "same"))


def ld_loss_terms(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(L_LD, mean cosine) over the pixels that have a mask.

    L_LD = mean over valid pixels of (1 - cos(M, M_hat)) + |M - M_hat|_1 where the L1 is the mean over the d
    channels (so both terms are O(1) whatever d is). Pixels without a mask (index -1) carry no supervision:
    the paper's LD map is undefined there. With no valid pixel both are 0 (and the graph stays connected).
    pred, target [..., d]; valid [...] bool.
    """
    cos = F.cosine_similarity(pred, target, dim=-1, eps=1e-8)  # [...]
    l1 = (pred - target).abs().mean(-1)  # [...]
    w = valid.to(pred.dtype)
    n = w.sum().clamp_min(1.0)
    loss = ((1.0 - cos + l1) * w).sum() / n
    mean_cos = (cos * w).sum() / n
    return loss, mean_cos


def sem_alpha_loss(alpha: torch.Tensor, covered: torch.Tensor) -> torch.Tensor:
    """Mean |alpha_s - covered| over all pixels: the rendered semantic alpha [..., 1] against the mask coverage
    [...] (1 where some mask covers the pixel, 0 elsewhere)."""
    return (alpha[..., 0] - covered.to(alpha.dtype)).abs().mean()


def mask_contrastive_loss(feats: torch.Tensor, ids: torch.Tensor, valid: torch.Tensor,
                          temperature: float = 0.1) -> torch.Tensor:
    """Supervised-contrastive loss (Khosla et al. 2020) over mask identities: the "w/o LD supervision" term.

    feats [P, d] rendered LD features of P sampled pixels, ids [P] their mask id (any integer; equal = same
    mask), valid [P] bool (pixels without a mask take no part). With z = feats / |feats| and s_ij = z_i.z_j / t:
        L = mean_{i: |P(i)| >= 1}  -1/|P(i)| sum_{p in P(i)} log( exp(s_ip) / sum_{a != i} exp(s_ia) )
    where a ranges over the valid pixels other than i, P(i) = {p valid, p != i, ids_p = ids_i}. It pulls the
    features of one mask together and pushes different masks apart, and never looks at a code: only the ids.
    0 (graph kept) when no anchor has a positive. Dense [P, P]; P is a few thousand.
    """
    z = F.normalize(feats, dim=-1, eps=1e-8)  # [P, d]
    s = z @ z.T / temperature  # [P, P]
    P = len(z)
    eye = torch.eye(P, dtype=torch.bool, device=z.device)
    pair = valid[:, None] & valid[None, :] & ~eye  # [P, P] candidates a != i
    # a huge finite negative, not -inf: exp() of it is exactly 0 next to any real logit, and a row without any
    # candidate stays finite (its gradient would be NaN through logsumexp of all -inf)
    s = s.masked_fill(~pair, torch.finfo(s.dtype).min / 4)
    log_den = torch.logsumexp(s, dim=1, keepdim=True)  # [P, 1]
    pos = pair & (ids[:, None] == ids[None, :])  # [P, P]
    n_pos = pos.sum(1)  # [P]
    log_prob = (s - log_den).masked_fill(~pos, 0.0)  # [P, P], finite on positives
    per_anchor = -log_prob.sum(1) / n_pos.clamp_min(1)  # [P]
    has = (n_pos > 0).to(feats.dtype)
    return (per_anchor * has).sum() / has.sum().clamp_min(1.0)


def mask_contrastive_loss_reference(feats: torch.Tensor, ids: torch.Tensor, valid: torch.Tensor,
                                    temperature: float = 0.1) -> torch.Tensor:
    """Loop form of `mask_contrastive_loss` (tests only)."""
    z = F.normalize(feats, dim=-1, eps=1e-8)
    terms = []
    for i in range(len(z)):
        if not valid[i]:
            continue
        others = [a for a in range(len(z)) if a != i and valid[a]]
        positives = [p for p in others if ids[p] == ids[i]]
        if not positives:
            continue
        den = torch.logsumexp(torch.stack([z[i] @ z[a] / temperature for a in others]), 0)
        terms.append(-torch.stack([z[i] @ z[p] / temperature - den for p in positives]).mean())
    return torch.stack(terms).mean() if terms else feats.sum() * 0.0


def ld_loss(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """L_LD (see `ld_loss_terms`)."""
    return ld_loss_terms(pred, target, valid)[0]


def psnr(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """PSNR in dB for images in [0, 1] (mean squared error over everything)."""
    mse = ((pred - target) ** 2).mean()
    return -10.0 * torch.log10(mse.clamp_min(1e-20))


def psnr_from_mse(mse: float) -> float:
    return -10.0 * math.log10(max(mse, 1e-20))
