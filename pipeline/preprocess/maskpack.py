"""Full SAM masks, stored compactly: each mask cropped to its tight box and bit-packed into one flat array.

The embed stage needs every mask whole (masks overlap; the segmentation map keeps only the last one per pixel),
and dense [M, H, W] bool would be gigabytes for a LERF-sized scene. Cropped bits are ~1% of that.
"""

from __future__ import annotations

import numpy as np


def pack(masks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """bool [M,H,W] -> (bits uint8 [B], offsets int64 [M], crops int32 [M,4] (y0, x0, h, w))."""
    chunks, offsets, crops, pos = [], [], [], 0
    for m in masks:
        ys, xs = np.nonzero(m.any(1))[0], np.nonzero(m.any(0))[0]
        if len(ys) == 0:
            y0 = x0 = h = w = 0
            b = np.zeros(0, np.uint8)
        else:
            y0, x0, h, w = ys[0], xs[0], ys[-1] - ys[0] + 1, xs[-1] - xs[0] + 1
            b = np.packbits(m[y0:y0 + h, x0:x0 + w].ravel())
        chunks.append(b)
        offsets.append(pos)
        crops.append((y0, x0, h, w))
        pos += len(b)
    bits = np.concatenate(chunks) if chunks else np.zeros(0, np.uint8)
    return bits, np.asarray(offsets, np.int64).reshape(-1), np.asarray(crops, np.int32).reshape(-1, 4)


def span(offsets: np.ndarray, crops: np.ndarray) -> tuple[int, int]:
    """[start, end) of `bits` that holds the given rows, so a reader can fetch only that slice (no rows: 0, 0)."""
    if len(offsets) == 0:
        return 0, 0
    ends = np.asarray(offsets, np.int64) + (crops[:, 2].astype(np.int64) * crops[:, 3] + 7) // 8  # [M]
    return int(np.min(offsets)), int(ends.max())


def unpack(bits: np.ndarray, offsets: np.ndarray, crops: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Inverse of `pack` for the given rows: -> bool [M,H,W]."""
    H, W = hw
    out = np.zeros((len(offsets), H, W), bool)
    for i, (o, (y0, x0, h, w)) in enumerate(zip(offsets, crops)):
        n = int(h) * int(w)
        if n:
            nbytes = (n + 7) // 8
            out[i, y0:y0 + h, x0:x0 + w] = np.unpackbits(bits[o:o + nbytes], count=n).reshape(h, w).astype(bool)
    return out
