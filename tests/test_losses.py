from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pipeline.train.losses import l1_loss, ld_loss, ld_loss_terms, photometric_loss, psnr, ssim, ssim_map, ssim_metric


def ssim_reference(x: np.ndarray, y: np.ndarray, padding: str) -> float:
    """Direct SSIM: for every pixel and channel, the explicitly weighted 11x11 window statistics (zero padding
    for "same", only interior windows for "valid"), as in the 3DGS formula."""
    r, sigma = 5, 1.5
    t = np.arange(-r, r + 1)
    g1 = np.exp(-(t ** 2) / (2 * sigma ** 2))
    g1 /= g1.sum()
    w = np.outer(g1, g1)
    H, W, C = x.shape
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    if padding == "same":
        xp, yp = (np.pad(a, ((r, r), (r, r), (0, 0))) for a in (x, y))
        rows, cols = range(H), range(W)
    else:
        xp, yp = x, y
        rows, cols = range(H - 2 * r), range(W - 2 * r)
    vals = []
    for i in rows:
        for j in cols:
            for c in range(C):
                a, b = xp[i:i + 2 * r + 1, j:j + 2 * r + 1, c], yp[i:i + 2 * r + 1, j:j + 2 * r + 1, c]
                ma, mb = (w * a).sum(), (w * b).sum()
                va, vb = (w * a * a).sum() - ma ** 2, (w * b * b).sum() - mb ** 2
                cov = (w * a * b).sum() - ma * mb
                vals.append(((2 * ma * mb + c1) * (2 * cov + c2)) / ((ma ** 2 + mb ** 2 + c1) * (va + vb + c2)))
    return float(np.mean(vals))


@pytest.mark.parametrize("padding", ["same", "valid"])
def test_ssim_identical_is_one(padding):
    x = torch.rand(2, 20, 24, 3, generator=torch.Generator().manual_seed(0))
    assert ssim(x, x, padding).item() == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("padding", ["same", "valid"])
def test_ssim_matches_direct_reference(padding):
    g = torch.Generator().manual_seed(1)
    x = torch.rand(1, 17, 19, 2, generator=g)
    y = (x + 0.2 * torch.randn(1, 17, 19, 2, generator=g)).clamp(0, 1)
    ref = ssim_reference(x[0].double().numpy(), y[0].double().numpy(), padding)
    assert ssim(x, y, padding).item() == pytest.approx(ref, abs=1e-5)
    assert ssim(x.double(), y.double(), padding).item() == pytest.approx(ref, abs=1e-10)
    assert ref < 0.95  # the images really differ


def test_ssim_of_constant_images_closed_form():
    a, b = 0.3, 0.7  # constant images: variances 0, so SSIM = (2ab + C1) / (a^2 + b^2 + C1)
    x, y = torch.full((1, 15, 15, 1), a, dtype=torch.float64), torch.full((1, 15, 15, 1), b, dtype=torch.float64)
    c1 = 0.01 ** 2
    assert ssim(x, y, "valid").item() == pytest.approx((2 * a * b + c1) / (a * a + b * b + c1), abs=1e-12)
    assert ssim_map(x, y, padding="valid").shape == (1, 5, 5, 1)


def _flat_pair(device: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Piecewise-constant image and a copy off by ~1/255: the flat regions where E[x^2] - mu^2 cancels."""
    g = torch.Generator().manual_seed(3)
    blocks = torch.rand(1, 8, 8, 3, generator=g)  # [1, 8, 8, 3]
    x = blocks.repeat_interleave(12, 1).repeat_interleave(12, 2)  # [1, 96, 96, 3]
    y = (x + 0.004 * torch.randn(x.shape, generator=g)).clamp(0, 1)
    return x.to(device), y.to(device)


def test_ssim_metric_is_float64_valid_ssim():
    x, y = _flat_pair("cpu")
    ref = ssim_reference(x[0, :30, :30].double().numpy(), y[0, :30, :30].double().numpy(), "valid")
    assert ssim_metric(x[:, :30, :30], y[:, :30, :30]).item() == pytest.approx(ref, abs=1e-12)
    assert ssim_metric(x, y).dtype == torch.float64
    assert 0.5 < ssim_metric(x, y).item() < 1.0


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_ssim_metric_on_cuda_equals_cpu_and_stays_below_one():
    x, y = _flat_pair("cpu")
    cpu = ssim_metric(x, y).item()
    cuda = ssim_metric(x.cuda(), y.cuda()).item()
    assert cuda == pytest.approx(cpu, abs=1e-9)
    assert cuda < 1.0


def test_photometric_is_weighted_l1_plus_dssim():
    g = torch.Generator().manual_seed(2)
    x, y = torch.rand(1, 16, 16, 3, generator=g), torch.rand(1, 16, 16, 3, generator=g)
    expected = 0.8 * l1_loss(x, y) + 0.2 * (1 - ssim(x, y, "same"))
    torch.testing.assert_close(photometric_loss(x, y, 0.2), expected)
    assert photometric_loss(x, x, 0.2).item() == pytest.approx(0.0, abs=1e-6)


def test_ld_loss_only_counts_valid_pixels_and_known_values():
    g = torch.Generator().manual_seed(3)
    t = torch.randn(2, 5, 6, 4, generator=g)
    valid = torch.rand(2, 5, 6, generator=g) > 0.5
    assert ld_loss(t, t, valid).item() == pytest.approx(0.0, abs=1e-6)
    # pred = -target: cos = -1 -> 2, plus mean |2t| over channels, averaged over valid pixels
    expected = (2 + (2 * t).abs().mean(-1))[valid].mean()
    assert ld_loss(-t, t, valid).item() == pytest.approx(expected.item(), rel=1e-5)
    # changing invalid pixels changes nothing
    p = torch.randn(2, 5, 6, 4, generator=g)
    p2 = p.clone()
    p2[~valid] = 100.0
    torch.testing.assert_close(ld_loss(p, t, valid), ld_loss(p2, t, valid))
    loss, cos = ld_loss_terms(p, t, valid)
    ref_cos = torch.nn.functional.cosine_similarity(p, t, dim=-1)[valid].mean()
    torch.testing.assert_close(cos, ref_cos)


def test_ld_loss_without_valid_pixels_is_zero_with_finite_grad():
    p = torch.randn(1, 3, 3, 4, requires_grad=True)
    loss = ld_loss(p, torch.randn(1, 3, 3, 4), torch.zeros(1, 3, 3, dtype=torch.bool))
    loss.backward()
    assert loss.item() == 0.0 and torch.isfinite(p.grad).all()


def test_psnr_known_value():
    x = torch.zeros(1, 4, 4, 3)
    assert psnr(x + 0.1, x).item() == pytest.approx(20.0, abs=1e-4)
    assert math.isfinite(psnr(x, x).item())
