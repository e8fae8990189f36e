"""Per-pixel supervision, looked up through the segmentation maps (never stored densely per pixel)."""

from __future__ import annotations

import numpy as np

from pipeline.core.errors import InputError


def row_index(masks_store, levels: tuple[str, ...]) -> np.ndarray:
    """int32 [V, L, H, W]: the feature/PCA row of each pixel's mask for each requested level (-1 = none)."""
    have = list(masks_store.attrs["levels"])
    missing = [lv for lv in levels if lv not in have]
    if missing:
        raise InputError(f"{masks_store.path}: level '{missing[0]}' was not segmented (levels: {have})")
    seg = masks_store.array("seg")
    offsets = masks_store["offsets"]  # [V, Ls]
    V = offsets.shape[0]
    H, W = masks_store.sizes["H"], masks_store.sizes["W"]
    out = np.full((V, len(levels), H, W), -1, np.int32)
    for v in range(V):
        s = np.asarray(seg[v])  # [Ls, H, W]
        for j, lv in enumerate(levels):
            li = have.index(lv)
            out[v, j] = np.where(s[li] >= 0, s[li] + offsets[v, li], -1)
    return out


def check_same_scene(a, b) -> None:
    """Stores made from different scenes (or different imports) must not be combined."""
    if a.attrs.get("scene") != b.attrs.get("scene"):
        raise InputError(f"{b.path} is from scene {b.attrs.get('scene')!r} but {a.path} is from "
                         f"{a.attrs.get('scene')!r}")
