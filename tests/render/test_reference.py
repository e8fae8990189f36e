"""The dense reference against hand-computed compositing (the oracle must itself be right)."""

from __future__ import annotations

import math

import pytest
import torch

from pipeline.render import reference
from pipeline.render.reference import rasterize_reference

D64 = torch.float64


def _cam(w: int = 9, h: int = 7, f: float = 10.0):
    K = torch.tensor([[[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]]], dtype=D64)
    return torch.eye(4, dtype=D64)[None], K, w, h


def _gauss(xs, depths, opac, colors, scale=0.05):
    n = len(xs)
    means = torch.tensor([[x, 0.0, z] for x, z in zip(xs, depths)], dtype=D64)
    quats = torch.tensor([[1.0, 0, 0, 0]] * n, dtype=D64)
    scales = torch.full((n, 3), scale, dtype=D64)
    return means, quats, scales, torch.tensor(opac, dtype=D64), torch.tensor(colors, dtype=D64)


def test_single_gaussian_centre_pixel() -> None:
    vm, K, w, h = _cam()
    # mean projects exactly onto pixel centre (4.5, 3.5): x = 0, y = 0 with cx = 4.5, cy = 3.5
    g = _gauss([0.0], [2.0], [0.6], [[0.2, 0.4, 0.8]])
    bg = torch.tensor([[1.0, 0.0, 0.5]], dtype=D64)
    img, alpha, radii = rasterize_reference(*g, vm, K, w, h, backgrounds=bg)
    assert img.shape == (1, h, w, 3) and alpha.shape == (1, h, w, 1)
    torch.testing.assert_close(alpha[0, 3, 4, 0], torch.tensor(0.6, dtype=D64))  # sigma = 0 at the centre
    torch.testing.assert_close(img[0, 3, 4], 0.6 * g[4][0] + 0.4 * bg[0])
    # a neighbour pixel: sigma = 0.5 * a * 1^2 with a = 1 / (var2d + 0.3), var2d = (f * s / z)^2
    var = (10.0 * 0.05 / 2.0) ** 2 + 0.3
    torch.testing.assert_close(alpha[0, 3, 5, 0], torch.tensor(0.6 * math.exp(-0.5 / var), dtype=D64))
    assert radii.tolist() == [[[math.ceil(min(3.33, math.sqrt(2 * math.log(0.6 * 255))) * math.sqrt(var))] * 2]]


def test_depth_order_and_transmittance() -> None:
    vm, K, w, h = _cam()
    c_near, c_far = [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]
    # given far-first, composited near-first
    g = _gauss([0.0, 0.0], [3.0, 2.0], [0.5, 0.5], [c_far, c_near])
    img, alpha, _ = rasterize_reference(*g, vm, K, w, h)
    torch.testing.assert_close(img[0, 3, 4], torch.tensor([0.5, 0.25, 0.0], dtype=D64))
    torch.testing.assert_close(alpha[0, 3, 4, 0], torch.tensor(0.75, dtype=D64))


def test_early_stop_excludes_the_crossing_gaussian() -> None:
    vm, K, w, h = _cam()
    # opacity 0.95: T = 0.05, 0.0025, 1.25e-4, then 6.25e-6 <= 1e-4 -> the 4th and 5th are not drawn
    cols = [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [9.0, 9.0, 9.0], [7.0, 7.0, 7.0]]
    g = _gauss([0.0] * 5, [2.0, 2.1, 2.2, 2.3, 2.4], [0.95] * 5, cols)
    img, alpha, _ = rasterize_reference(*g, vm, K, w, h)
    torch.testing.assert_close(img[0, 3, 4], torch.tensor([0.95, 0.0475, 0.002375], dtype=D64))
    torch.testing.assert_close(alpha[0, 3, 4, 0], torch.tensor(1 - 1.25e-4, dtype=D64))


def test_alpha_clamp_and_threshold() -> None:
    vm, K, w, h = _cam()
    img, alpha, _ = rasterize_reference(*_gauss([0.0], [2.0], [1.0], [[1.0]]), vm, K, w, h)
    torch.testing.assert_close(alpha[0, 3, 4, 0], torch.tensor(0.999, dtype=D64))  # min(0.999, .)
    # alpha just under 1/255 at a pixel contributes nothing there; just over does
    var = (10.0 * 0.05 / 2.0) ** 2 + 0.3
    decay = math.exp(-0.5 / var)  # alpha ratio one pixel off the centre
    for o, drawn in [(0.999 / 255 / decay, False), (1.001 / 255 / decay, True)]:
        _, a, _ = rasterize_reference(*_gauss([0.0], [2.0], [o], [[1.0]]), vm, K, w, h)
        assert (a[0, 3, 5, 0] > 0).item() is drawn


@pytest.mark.parametrize("sh", [None, 1])
def test_empty_scene_is_background(sh) -> None:
    vm, K, w, h = _cam()
    e = torch.zeros(0, 3, dtype=D64)
    cols = torch.zeros(0, 2, dtype=D64) if sh is None else torch.zeros(0, 4, 3, dtype=D64)
    d = 2 if sh is None else 3
    bg = torch.arange(d, dtype=D64)[None]
    img, alpha, radii = rasterize_reference(
        e, torch.zeros(0, 4, dtype=D64), e, torch.zeros(0, dtype=D64), cols, vm, K, w, h, sh_degree=sh, backgrounds=bg
    )
    assert torch.all(alpha == 0) and torch.all(img == bg[0]) and radii.shape == (1, 0, 2)


def test_reference_constants_match_gsplat() -> None:
    assert reference.MAX_ALPHA == 0.999 and reference.T_EPS == 1e-4
