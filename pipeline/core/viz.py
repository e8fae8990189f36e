"""Pictures people look at: evaluation panels, heatmaps, mask overlays, small charts. Headless and offline.

matplotlib is imported lazily and only through its colormap registry and the Agg canvas (never pyplot, never a
global backend switch); text uses Pillow's built-in default font, so nothing is downloaded or looked up.
"""

from __future__ import annotations

import colorsys
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

GT_COLOR = (40, 220, 60)
PRED2D_COLOR = (235, 50, 50)
PRED3D_COLOR = (40, 120, 255)
_BAR = 20  # label bar height, px


def to_uint8_rgb(img: np.ndarray) -> np.ndarray:
    """[H, W], [H, W, 1|3|4], uint8 or float in [0, 1] -> uint8 [H, W, 3]."""
    a = np.asarray(img)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[-1] not in (1, 3, 4):
        raise ValueError(f"expected an image [H, W] or [H, W, 1|3|4], got shape {a.shape}")
    if a.shape[-1] == 1:
        a = np.repeat(a, 3, axis=-1)
    a = a[..., :3]
    if a.dtype != np.uint8:
        a = np.clip(np.nan_to_num(a.astype(np.float64)) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(a)


def label_colors(n: int) -> np.ndarray:
    """n distinct, deterministic colours uint8 [n, 3] (golden-ratio hue steps, alternating value)."""
    out = np.zeros((max(n, 0), 3), dtype=np.uint8)
    for i in range(max(n, 0)):
        h = (i * 0.618033988749895) % 1.0
        v = 0.95 if i % 2 == 0 else 0.75
        r, g, b = colorsys.hsv_to_rgb(h, 0.75, v)
        out[i] = (round(r * 255), round(g * 255), round(b * 255))
    return out


def heatmap(heat: np.ndarray, cmap: str = "turbo", vmin: float | None = None,
            vmax: float | None = None) -> np.ndarray:
    """Scalar map [H, W] -> uint8 [H, W, 3] through a matplotlib colormap, min-max scaled unless vmin/vmax given."""
    from matplotlib import colormaps  # lazy: importing matplotlib costs ~0.3 s

    h = np.nan_to_num(np.asarray(heat, dtype=np.float64))
    if h.ndim == 3 and h.shape[-1] == 1:
        h = h[..., 0]
    lo = float(h.min()) if vmin is None else float(vmin)
    hi = float(h.max()) if vmax is None else float(vmax)
    n = np.clip((h - lo) / (hi - lo), 0.0, 1.0) if hi > lo else np.zeros_like(h)
    rgba = colormaps[cmap](n)                                                     # [H, W, 4] float in [0, 1]
    return to_uint8_rgb(rgba[..., :3])


def heatmap_overlay(rgb: np.ndarray, heat: np.ndarray, alpha: float = 0.6, cmap: str = "turbo",
                    vmin: float | None = None, vmax: float | None = None) -> np.ndarray:
    """Blend a colour-mapped heat map over an image -> uint8 [H, W, 3]."""
    base = to_uint8_rgb(rgb).astype(np.float32)
    col = heatmap(heat, cmap, vmin, vmax).astype(np.float32)
    if col.shape != base.shape:
        raise ValueError(f"heat map {col.shape[:2]} and image {base.shape[:2]} differ in size")
    return np.clip((1 - alpha) * base + alpha * col + 0.5, 0, 255).astype(np.uint8)


def _boundary(m: np.ndarray) -> np.ndarray:
    inner = m.copy()
    inner[1:] &= m[:-1]
    inner[:-1] &= m[1:]
    inner[:, 1:] &= m[:, :-1]
    inner[:, :-1] &= m[:, 1:]
    return m & ~inner


def mask_overlay(rgb: np.ndarray, mask: np.ndarray, color: Sequence[int] = PRED2D_COLOR,
                 alpha: float = 0.45) -> np.ndarray:
    """Tint the mask's pixels with `color` and draw its outline -> uint8 [H, W, 3]."""
    out = to_uint8_rgb(rgb).astype(np.float32)
    m = np.asarray(mask) != 0
    if m.shape != out.shape[:2]:
        raise ValueError(f"mask {m.shape} and image {out.shape[:2]} differ in size")
    c = np.asarray(color, dtype=np.float32)
    out[m] = (1 - alpha) * out[m] + alpha * c
    out[_boundary(m)] = c
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def _font(size: int) -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    try:
        return ImageFont.load_default(size=size)  # Pillow >= 10.1: built-in scalable font, no file lookup
    except TypeError:
        return ImageFont.load_default()


def _labelled(tile: np.ndarray, text: str, bar: int = _BAR) -> np.ndarray:
    h, w = tile.shape[:2]
    canvas = Image.new("RGB", (w, h + bar), (25, 25, 25))
    canvas.paste(Image.fromarray(tile), (0, bar))
    ImageDraw.Draw(canvas).text((4, 3), text, fill=(240, 240, 240), font=_font(bar - 6))
    return np.asarray(canvas)


def _resize(tile: np.ndarray, width: int | None) -> np.ndarray:
    if width is None or tile.shape[1] == width:
        return tile
    h = max(1, round(tile.shape[0] * width / tile.shape[1]))
    return np.asarray(Image.fromarray(tile).resize((width, h), Image.BILINEAR))


def eval_panel(rgb: np.ndarray, gt_mask: np.ndarray | None, relevancy: np.ndarray | None,
               pred2d: np.ndarray | None, pred3d: np.ndarray | None, title: str,
               labels: Sequence[str] = ("RGB", "GT", "relevancy", "2D prediction", "3D prediction", "3D ceiling"),
               tile_width: int | None = None, ceiling3d: np.ndarray | None = None) -> np.ndarray:
    """Side by side: RGB | GT overlay | relevancy heatmap | 2D prediction | 3D prediction [| 3D ceiling: the
    same protocol on perfect per-Gaussian labels], labels and a title on top.

    Any of the masks/maps may be None (drawn as a grey "n/a" tile). Returns uint8 [H', W', 3].
    """
    base = to_uint8_rgb(rgb)
    h, w = base.shape[:2]
    blank = np.full((h, w, 3), 60, dtype=np.uint8)
    tiles = [
        base,
        mask_overlay(base, gt_mask, GT_COLOR) if gt_mask is not None else blank,
        heatmap_overlay(base, relevancy) if relevancy is not None else blank,
        mask_overlay(base, pred2d, PRED2D_COLOR) if pred2d is not None else blank,
        mask_overlay(base, pred3d, PRED3D_COLOR) if pred3d is not None else blank,
    ]
    missing = [gt_mask is None, relevancy is None, pred2d is None, pred3d is None]
    if ceiling3d is not None:
        tiles.append(mask_overlay(base, ceiling3d, PRED3D_COLOR))
        missing.append(False)
    names = list(labels) + [""] * (len(tiles) - len(labels))
    out_tiles = []
    for i, t in enumerate(tiles):
        text = names[i] + (" (n/a)" if i > 0 and missing[i - 1] else "")
        out_tiles.append(_labelled(_resize(t, tile_width), text))
    row = np.concatenate(out_tiles, axis=1)
    return _labelled(row, title, bar=_BAR + 6)


def save_png(path: str | Path, img: np.ndarray) -> Path:
    """Write uint8 [H, W] or [H, W, 3|4] as PNG atomically (temporary sibling, then rename)."""
    a = np.asarray(img)
    if a.dtype != np.uint8 or not (a.ndim == 2 or (a.ndim == 3 and a.shape[-1] in (3, 4))):
        raise ValueError(f"save_png expects uint8 [H, W] or [H, W, 3|4], got {a.dtype} {a.shape}")
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp")
    Image.fromarray(a).save(tmp, format="PNG")
    os.replace(tmp, p)
    return p


def _figure_to_array(fig) -> np.ndarray:  # noqa: ANN001 - matplotlib Figure, imported lazily
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def bar_chart(labels: Sequence[str], values: Sequence[float], title: str = "", ylabel: str = "",
              size: tuple[float, float] = (6.0, 3.5), dpi: int = 100) -> np.ndarray:
    """A bar chart as uint8 [H, W, 3] (e.g. per-class IoU)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=dpi)
    ax = fig.add_subplot()
    ax.bar(range(len(values)), list(values), color=[tuple(c / 255) for c in label_colors(len(values))])
    ax.set_xticks(range(len(labels)), list(labels), rotation=45, ha="right", fontsize=7)
    ax.set_title(title)
    ax.set_ylabel(ylabel)
    fig.tight_layout()
    return _figure_to_array(fig)


def line_plot(x: Sequence[float], series: Mapping[str, Sequence[float]], title: str = "", xlabel: str = "",
              ylabel: str = "", size: tuple[float, float] = (6.0, 3.5), dpi: int = 100) -> np.ndarray:
    """Curves sharing an x axis (e.g. losses over iterations) as uint8 [H, W, 3]."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=dpi)
    ax = fig.add_subplot()
    for (name, ys), c in zip(series.items(), label_colors(len(series))):
        ax.plot(list(x), list(ys), label=name, color=tuple(c / 255))
    ax.set_title(title)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if series:
        ax.legend(fontsize=7)
    fig.tight_layout()
    return _figure_to_array(fig)
