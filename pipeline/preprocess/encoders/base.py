"""Shared types of the segmenters and language encoders, so stages can swap SAM/CLIP for the oracles.

Masks live on the CPU as numpy arrays (they cross the store boundary); encoders take/return numpy too.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
import torch

LEVELS: tuple[str, ...] = ("default", "s", "m", "l")


def resolve_device(device: str | torch.device | None = None) -> torch.device:
    """None/"auto" -> cuda when available, else cpu."""
    if device is None or device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


@dataclass(frozen=True)
class LevelMasks:
    """The masks of one (view, level), in the order that defines mask ids (and the segmap painting order).

    boxes are XYWH as SAM writes them: w = x_max - x_min, h = y_max - y_min (one less than the pixel extent),
    which is what LangSplat's bbox crop `img[y:y+h, x:x+w]` then uses.
    """

    masks: np.ndarray  # bool [M, H, W]
    boxes: np.ndarray  # float32 [M, 4] XYWH (SAM convention)
    scores: np.ndarray  # float32 [M] (SAM: predicted_iou * stability_score; oracle: 1)
    object_ids: np.ndarray | None = None  # int32 [M], only the oracle segmenter knows them

    def __post_init__(self) -> None:
        m = self.masks
        if m.ndim != 3 or m.dtype != np.bool_:
            raise ValueError(f"LevelMasks.masks must be bool [M,H,W], got {m.dtype} {m.shape}")
        if self.boxes.shape != (m.shape[0], 4) or self.scores.shape != (m.shape[0],):
            raise ValueError(f"LevelMasks: boxes {self.boxes.shape} / scores {self.scores.shape} do not fit {m.shape[0]} masks")
        if self.object_ids is not None and self.object_ids.shape != (m.shape[0],):
            raise ValueError(f"LevelMasks: object_ids {self.object_ids.shape} do not fit {m.shape[0]} masks")

    def __len__(self) -> int:
        return int(self.masks.shape[0])

    @property
    def hw(self) -> tuple[int, int]:
        return int(self.masks.shape[1]), int(self.masks.shape[2])

    @staticmethod
    def empty(h: int, w: int) -> "LevelMasks":
        """A level without masks keeps its image size, so its segmap is still [H,W] of -1."""
        return LevelMasks(np.zeros((0, h, w), bool), np.zeros((0, 4), np.float32), np.zeros((0,), np.float32))


@dataclass(frozen=True)
class ViewMasks:
    """All levels of one view, keyed by level name ("default", "s", "m", "l")."""

    levels: dict[str, LevelMasks] = field(default_factory=dict)


def segmap(level: LevelMasks) -> np.ndarray:
    """int32 [H,W]: index of the last mask (list order) covering each pixel, -1 where none (LangSplat mask2segmap)."""
    m = level.masks  # [M, H, W]
    n, h, w = m.shape
    if n == 0:
        return np.full((h, w), -1, np.int32)
    rev = m[::-1]  # [M, H, W], last mask first
    last = (n - 1 - rev.argmax(axis=0)).astype(np.int32)  # [H, W]
    return np.where(rev.any(axis=0), last, np.int32(-1)).astype(np.int32)


def segmap_reference(level: LevelMasks) -> np.ndarray:
    """Slow, obvious version of `segmap` (LangSplat's loop), for tests."""
    h, w = level.hw
    out = -np.ones((h, w), np.int32)
    for i in range(len(level)):
        out[level.masks[i]] = i
    return out


def masks_to_boxes_xywh(masks: np.ndarray) -> np.ndarray:
    """float32 [M,4] XYWH of bool masks [M,H,W], SAM's convention (w = x_max - x_min; empty mask -> 0,0,0,0)."""
    n = masks.shape[0]
    out = np.zeros((n, 4), np.float32)
    if n == 0:
        return out
    rows = masks.any(axis=2)  # [M, H]
    cols = masks.any(axis=1)  # [M, W]
    nonempty = rows.any(axis=1)
    h, w = masks.shape[1:]
    y0 = rows.argmax(axis=1)
    y1 = h - 1 - rows[:, ::-1].argmax(axis=1)
    x0 = cols.argmax(axis=1)
    x1 = w - 1 - cols[:, ::-1].argmax(axis=1)
    out[:, 0], out[:, 1], out[:, 2], out[:, 3] = x0, y0, x1 - x0, y1 - y0
    out[~nonempty] = 0
    return out


@runtime_checkable
class Segmenter(Protocol):
    """Masks of one view at every configured level. `stem` is the image file name without extension."""

    levels: tuple[str, ...]

    def segment(self, image: np.ndarray, stem: str) -> ViewMasks:  # image uint8 [H,W,3] RGB
        ...


@runtime_checkable
class TextEncoder(Protocol):
    dim: int

    def encode_text(self, texts: list[str]) -> np.ndarray:  # [Q, dim] unit float32
        ...


@runtime_checkable
class ImageEncoder(Protocol):
    dim: int

    def encode_crops(self, crops: np.ndarray) -> np.ndarray:
        """crops uint8 [B,224,224,3] (0..255) or float32 (already /255) -> [B, dim] unit float32."""
        ...


@runtime_checkable
class MaskEmbedder(Protocol):
    """One unit feature per mask of a level: what the embed stage calls, for CLIP and the oracle alike."""

    dim: int

    def embed_masks(self, image: np.ndarray, level: LevelMasks, view_index: int) -> np.ndarray:  # [M, dim]
        ...


@runtime_checkable
class ObjectEmbedder(Protocol):
    """A MaskEmbedder whose features depend on the masks' object ids alone (the oracle): embed_views then reads
    the ids from masks.zarr instead of decoding images and masks."""

    def embed_objects(self, object_ids: np.ndarray, view_index: int) -> np.ndarray:  # int32 [M] -> [M, dim]
        ...


@runtime_checkable
class BatchMaskEmbedder(Protocol):
    """A MaskEmbedder that embeds several levels' masks in shared batches: one [M_l, dim] array per level of
    `items` ((image uint8 [H,W,3], LevelMasks) pairs), in order, equal to embed_masks level by level."""

    def embed_many(self, items: Iterable[tuple[np.ndarray, LevelMasks]]) -> Iterator[np.ndarray]:
        ...
