from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pipeline.core.errors import InputError
from pipeline.models.field import FourierEncoding, GaussianFeatureField


def pe_reference(x: torch.Tensor, n_freqs: int) -> torch.Tensor:
    """Slow per-element NeRF encoding in the documented layout [x, sin(all f), cos(all f)]."""
    rows = []
    for p in x.tolist():
        sins = [math.sin(math.pi * 2.0 ** k * v) for k in range(n_freqs) for v in p]
        coss = [math.cos(math.pi * 2.0 ** k * v) for k in range(n_freqs) for v in p]
        rows.append(p + sins + coss)
    return torch.tensor(rows)


@pytest.mark.parametrize("n_freqs", [0, 4, 10])
def test_fourier_frequencies_are_as_configured(n_freqs):
    pe = FourierEncoding(n_freqs)
    expected = torch.tensor([math.pi * 2.0 ** k for k in range(n_freqs)], dtype=torch.float32)
    assert torch.equal(pe.freq_bands, expected)
    assert pe.out_dim == 3 + 6 * n_freqs
    x = torch.rand(7, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1
    out = pe(x)
    assert out.shape == (7, pe.out_dim)
    torch.testing.assert_close(out, pe_reference(x, n_freqs).float(), atol=2e-4, rtol=0)


def test_field_shapes_and_level_slice():
    torch.manual_seed(0)
    f = GaussianFeatureField(n_freqs=6, width=32, layers=3, n_levels=3, dim=16)
    assert len(f.layers) == 3 and f.layers[0].in_features == 3 * 13 + 3 and f.layers[-1].out_features == 48
    means, sh0 = torch.randn(20, 3), torch.randn(20, 1, 3)
    full = f(means, sh0)
    assert full.shape == (20, 3, 16)
    for lv in range(3):
        torch.testing.assert_close(f(means, sh0, level=lv), full[:, lv], rtol=1e-5, atol=1e-6)


def test_field_inputs_are_detached_but_params_train():
    f = GaussianFeatureField(n_freqs=4, width=16, layers=2, n_levels=2, dim=4)
    means = torch.randn(10, 3, requires_grad=True)
    sh0 = torch.randn(10, 1, 3, requires_grad=True)
    f(means, sh0, level=1).sum().backward()
    assert means.grad is None and sh0.grad is None
    assert f.layers[0].weight.grad is not None and f.layers[0].weight.grad.abs().sum() > 0


def test_bounds_are_robust_and_normalise_into_unit_box():
    f = GaussianFeatureField(n_freqs=2, width=8, layers=2, n_levels=1, dim=2)
    g = torch.Generator().manual_seed(0)
    means = torch.rand(1000, 3, generator=g) * 4 + 1  # in [1, 5]
    means[0] = torch.tensor([1e4, -1e4, 0.0])  # one far floater
    f.set_bounds(means)
    assert (f.bbox_max - f.bbox_min).max() < 6  # the floater did not stretch the box
    x = f.normalise(means)
    assert x.min() >= -1 and x.max() <= 1
    assert (x[1:].abs() < 1).float().mean() > 0.95  # the bulk of the scene is strictly inside


def test_from_arrays_round_trip():
    torch.manual_seed(1)
    f = GaussianFeatureField(n_freqs=5, width=24, layers=4, n_levels=2, dim=8)
    f.set_bounds(torch.randn(100, 3))
    arrays = f.state_arrays()
    assert all(isinstance(v, np.ndarray) for v in arrays.values())
    g = GaussianFeatureField.from_arrays(arrays)
    assert (g.pe.n_freqs, len(g.layers), g.n_levels, g.dim) == (5, 4, 2, 8)
    means, sh0 = torch.randn(9, 3), torch.randn(9, 1, 3)
    assert torch.equal(f(means, sh0), g(means, sh0))
    bad = dict(arrays)
    del bad["out_shape"]
    with pytest.raises(InputError, match="out_shape"):
        GaussianFeatureField.from_arrays(bad)


def test_contracted_encoding_keeps_the_middle_half_linear():
    from pipeline.models.field import GaussianFeatureField

    g = torch.Generator().manual_seed(0)
    near = torch.randn(900, 3, generator=g) * 0.2        # a dense middle (the table)
    far = torch.randn(300, 3, generator=g) * 3.0         # a wide floor
    means = torch.cat([near, far])
    f = GaussianFeatureField(n_freqs=2, width=8, layers=2, n_levels=1, dim=2)
    f.set_bounds(means)
    x = f.normalise(means)
    assert float(x.abs().max()) <= 1.0
    inside = x.abs().amax(1) <= 0.5
    assert 0.45 < float(inside.float().mean()) < 0.6   # half of the Gaussians (padded 5%) in the linear half
    # monotone along a ray and continuous at the box edge
    t = torch.linspace(0, 20, 8001)[:, None] * torch.tensor([[1.0, 0.3, -0.2]]) + (f.bbox_min + f.bbox_max) / 2
    y = f.normalise(t)[:, 0]
    assert bool((y[1:] >= y[:-1] - 1e-7).all()) and float((y[1:] - y[:-1]).abs().max()) < 0.05
    clamp = GaussianFeatureField(n_freqs=2, width=8, layers=2, n_levels=1, dim=2, contract=False)
    clamp.set_bounds(means)
    assert float(clamp.normalise(means).abs().max()) == 1.0  # the earlier box clamps the far floor
    back = GaussianFeatureField.from_arrays(f.state_arrays())
    torch.testing.assert_close(back.normalise(means), x)
