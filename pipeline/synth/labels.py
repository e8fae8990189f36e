"""Exact masks -> LERF-OVS label objects (one polygon per connected component; holes spliced in by a bridge).

The LERF evaluation rasterises each polygon with cv2.fillPoly after an int32 cast and OR-merges objects of one
category, so a component with a hole (a plate around an apple) is written as one polygon whose outline walks into
the hole and back along a zero-width cut; fillPoly's even-odd scanline fill leaves the hole empty.
"""

from __future__ import annotations

import cv2
import numpy as np


def _splice(outer: np.ndarray, hole: np.ndarray) -> np.ndarray:
    """Insert hole [m, 2] into outer [n, 2] at their closest vertex pair -> [n + m + 2, 2]."""
    d = ((outer[:, None, :].astype(np.int64) - hole[None, :, :]) ** 2).sum(-1)  # [n, m]
    i, j = np.unravel_index(int(np.argmin(d)), d.shape)
    return np.concatenate([outer[: i + 1], hole[j:], hole[: j + 1], outer[i:]], axis=0)


def mask_polygons(mask: np.ndarray) -> list[np.ndarray]:
    """bool [H, W] -> one int32 polygon [k, 2] (x, y) per 8-connected component, holes spliced in."""
    m = np.ascontiguousarray(mask.astype(np.uint8))
    contours, hier = cv2.findContours(m, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return []
    hier = hier[0]  # [C, 4] next, prev, first_child, parent
    polys = []
    for c, h in enumerate(hier):
        if h[3] != -1:
            continue
        poly = contours[c][:, 0, :]  # [k, 2]
        child = h[2]
        while child != -1:
            poly = _splice(poly, contours[child][:, 0, :])
            child = hier[child][0]
        polys.append(poly.astype(np.int32))
    return polys


def frame_objects(ids: np.ndarray, names: dict[int, str]) -> list[dict]:
    """LERF-OVS 'objects' list for one frame: category, bbox [x1, y1, x2, y2] (inclusive pixels), segmentation."""
    out = []
    present = set(np.unique(ids).tolist())
    for oid in sorted(names):
        if oid == 0 or oid not in present:
            continue
        for poly in mask_polygons(ids == oid):
            x1, y1 = poly.min(axis=0)
            x2, y2 = poly.max(axis=0)
            out.append({"category": names[oid],
                        "bbox": [float(x1), float(y1), float(x2), float(y2)],
                        "segmentation": [[float(x), float(y)] for x, y in poly]})
    return out


def rasterize_objects(objects: list[dict], height: int, width: int) -> dict[str, np.ndarray]:
    """The evaluation's GT rasterisation (int32 cast, fillPoly, OR per category) -> category -> bool [H, W]."""
    out: dict[str, np.ndarray] = {}
    for ob in objects:
        canvas = np.zeros((height, width), dtype=np.uint8)
        cv2.fillPoly(canvas, [np.asarray(ob["segmentation"], dtype=np.int32)], 1)
        cat = ob["category"]
        out[cat] = out.get(cat, np.zeros((height, width), bool)) | canvas.astype(bool)
    return out
