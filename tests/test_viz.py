"""pipeline.core.viz: panels and overlays have the promised shapes/colours and are written as real PNGs."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from pipeline.core import viz


def _rgb(h: int = 24, w: int = 32) -> np.ndarray:
    return (np.random.default_rng(0).random((h, w, 3)) * 255).astype(np.uint8)


def test_eval_panel_layout_and_missing_tiles():
    rgb = _rgb()
    gt = np.zeros((24, 32), bool)
    gt[5:10, 5:12] = True
    rel = np.linspace(0, 1, 24 * 32).reshape(24, 32)
    p = viz.eval_panel(rgb, gt, rel, gt, None, "frame_00041 / 'red apple' IoU 1.00")
    assert p.dtype == np.uint8 and p.ndim == 3 and p.shape[2] == 3
    assert p.shape[1] == 5 * 32
    assert p.shape[0] == 24 + 20 + 26
    top = 26 + 20
    np.testing.assert_array_equal(p[top:, :32], rgb)               # tile 1 is the RGB itself
    assert (p[top:, 4 * 32:] == 60).all()                          # missing 3D prediction: grey tile
    assert not np.array_equal(p[top:, 32:64], rgb)                 # GT overlay changed pixels
    assert p[:26].std() > 0                                        # the title was drawn
    small = viz.eval_panel(rgb, gt, rel, gt, gt, "t", tile_width=16)
    assert small.shape[1] == 5 * 16


def test_heatmap_overlay_colours():
    from matplotlib import colormaps

    rgb = _rgb()
    heat = np.zeros((24, 32))
    heat[0, 0] = 2.0
    full = viz.heatmap_overlay(rgb, heat, alpha=1.0)
    lo = np.round(np.array(colormaps["turbo"](0.0)[:3]) * 255)
    hi = np.round(np.array(colormaps["turbo"](1.0)[:3]) * 255)
    np.testing.assert_allclose(full[5, 5], lo, atol=1)
    np.testing.assert_allclose(full[0, 0], hi, atol=1)
    np.testing.assert_array_equal(viz.heatmap_overlay(rgb, heat, alpha=0.0), rgb)
    assert viz.heatmap(heat, "jet").shape == (24, 32, 3)
    with pytest.raises(ValueError):
        viz.heatmap_overlay(rgb, np.zeros((3, 3)))


def test_mask_overlay_only_touches_the_mask():
    rgb = _rgb()
    m = np.zeros((24, 32), bool)
    m[4:12, 4:12] = True
    out = viz.mask_overlay(rgb, m, (255, 0, 0))
    np.testing.assert_array_equal(out[~m], rgb[~m])
    assert (out[4, 4] == (255, 0, 0)).all()                         # outline
    assert out[8, 8, 0] >= rgb[8, 8, 0] and not np.array_equal(out[8, 8], rgb[8, 8])


def test_label_colors_deterministic_and_distinct():
    a, b = viz.label_colors(30), viz.label_colors(30)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (30, 3) and a.dtype == np.uint8
    assert len({tuple(c) for c in a}) == 30
    np.testing.assert_array_equal(viz.label_colors(5), a[:5])


def test_save_png_roundtrip(tmp_path: Path):
    img = _rgb()
    p = viz.save_png(tmp_path / "sub" / "panel.png", img)
    np.testing.assert_array_equal(np.asarray(Image.open(p)), img)
    assert [q.name for q in p.parent.iterdir()] == ["panel.png"]    # no temporary left behind
    with pytest.raises(ValueError):
        viz.save_png(tmp_path / "x.png", img.astype(np.float32))


def test_charts_are_images_without_pyplot():
    had_pyplot = "matplotlib.pyplot" in sys.modules
    bar = viz.bar_chart(["wall", "floor", "chair"], [0.5, 0.7, 0.1], title="IoU")
    line = viz.line_plot([0, 1, 2], {"loss": [3.0, 2.0, 1.5], "psnr": [10, 12, 13]}, title="train")
    for im in (bar, line):
        assert im.dtype == np.uint8 and im.ndim == 3 and im.shape[2] == 3 and im.std() > 0
    assert bar.shape[:2] == (350, 600)
    if not had_pyplot:
        assert "matplotlib.pyplot" not in sys.modules


def test_to_uint8_rgb_accepts_float_and_gray():
    f = np.full((2, 3), 0.5)
    out = viz.to_uint8_rgb(f)
    assert out.shape == (2, 3, 3) and (out == 128).all()
    with pytest.raises(ValueError):
        viz.to_uint8_rgb(np.zeros((2, 3, 2)))
