"""The LD render's fast path (field MLP on `footprint_mask`'s Gaussians only) against the obvious one (MLP on all).

The scenes put Gaussians behind the camera, beyond the image border and at opacities below gsplat's 1/255 cut,
so the mask really drops some, and some low-appearance-opacity Gaussians are drawn by the semantic opacity."""

from __future__ import annotations

import pytest
import torch

from pipeline.models.field import GaussianFeatureField
from pipeline.render import footprint_mask, rasterize
from pipeline.render.scene import render_ld


def _scene(n: int, device: str, seed: int = 0) -> tuple[dict, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * torch.tensor([2.0, 1.5, 1.5]) + torch.tensor([0.0, 0.0, 2.0])
    gauss = {
        "means": means,  # some behind the camera (z < 0.01), many outside the image
        "quats": torch.randn(n, 4, generator=g),
        "scales": torch.log(0.02 + 0.08 * torch.rand(n, 3, generator=g)),
        "opacities": torch.randn(n, generator=g) * 4.0,  # sigmoid below 1/255 for a few
        "sem_opacities": torch.randn(n, generator=g) * 4.0,
        "sh0": torch.randn(n, 1, 3, generator=g) * 0.5,
        "shN": torch.zeros(n, 3, 3),
    }
    gauss = {k: v.to(device).requires_grad_(k != "shN") for k, v in gauss.items()}
    K = torch.tensor([[[40.0, 0, 24], [0, 40.0, 18], [0, 0, 1]]] * 2, device=device)  # [2, 3, 3]
    w2c = torch.eye(4).repeat(2, 1, 1)
    w2c[1, 0, 3] = 0.4  # a second, shifted view
    return gauss, K, w2c.to(device)


def _field(device: str) -> GaussianFeatureField:
    torch.manual_seed(3)
    f = GaussianFeatureField(n_freqs=3, width=32, layers=3, n_levels=2, dim=5).to(device)
    f.set_bounds(torch.randn(100, 3, device=device))
    return f


def _render_and_grads(gauss, field, K, w2c, backend, visible_only):
    for t in list(gauss.values()) + list(field.parameters()):
        t.grad = None
    out = render_ld(gauss, field, K, w2c, 48, 36, 1, backend=backend, visible_only=visible_only)  # [2, 36, 48, 5]
    (out * torch.linspace(-1, 1, out.numel(), device=out.device).view_as(out)).sum().backward()
    grads = {k: v.grad.clone() for k, v in gauss.items() if v.grad is not None}
    grads.update({f"field.{k}": p.grad.clone() for k, p in field.named_parameters()})
    return out.detach(), grads


def _check(device: str, backend: str, n: int) -> None:
    gauss, K, w2c = _scene(n, device)
    field = _field(device)
    mask = footprint_mask(gauss["means"], gauss["quats"], torch.exp(gauss["scales"]), w2c, K, 48, 36,
                          backend=backend)
    assert 0 < int(mask.sum()) < n  # the scene really has Gaussians the fast path skips
    for opa in ("opacities", "sem_opacities"):  # superset of what either real opacity draws
        _, _, info = rasterize(gauss["means"], gauss["quats"], torch.exp(gauss["scales"]),
                               torch.sigmoid(gauss[opa]), torch.zeros(n, 3, device=device), w2c, K, 48, 36,
                               backend=backend)
        drawn = (info["radii"] > 0).all(-1).any(0)  # [N]
        assert bool((drawn & ~mask).sum() == 0)
        assert int(drawn.sum()) > 0
    fast, g_fast = _render_and_grads(gauss, field, K, w2c, backend, True)
    slow, g_slow = _render_and_grads(gauss, field, K, w2c, backend, False)
    assert float(slow.abs().max()) > 0
    torch.testing.assert_close(fast, slow, rtol=1e-5, atol=1e-6)
    assert g_fast.keys() == g_slow.keys()
    for k in g_slow:
        if device == "cpu":  # same summation order for every weight gradient: equal to rounding
            torch.testing.assert_close(g_fast[k], g_slow[k], rtol=1e-4, atol=1e-6, msg=lambda m: f"{k}: {m}")
        else:  # CUDA sums N vs n_vis rows in other orders (GEMM tiling, gsplat's atomics): relative L2
            rel = float((g_fast[k] - g_slow[k]).norm() / g_slow[k].norm().clamp_min(1e-30))
            assert rel < 1e-3, (k, rel)


def test_visible_only_field_equals_full_field_cpu():
    _check("cpu", "torch", 600)


def test_footprint_mask_of_no_gaussians_is_empty():
    e = torch.zeros(0, 3)
    m = footprint_mask(e, torch.zeros(0, 4), e, torch.eye(4)[None], torch.eye(3)[None], 8, 8)
    assert m.shape == (0,) and m.dtype == torch.bool


@pytest.mark.gpu
@pytest.mark.parametrize("backend", ["gsplat", "torch"])
def test_visible_only_field_equals_full_field_cuda(backend):
    _check("cuda", backend, 20_000)
