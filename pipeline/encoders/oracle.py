"""Offline stand-ins for SAM and CLIP, driven by the scene's oracle/ ground truth.

Segmenter: one mask per object id in oracle/masks/<stem>.png (uint16, 0 = none), ascending id; there are no
granularities in an id map, so every level gets the same masks (the same LevelMasks object).
Text: a deterministic, compositional embedding: the normalised sum of one Gaussian vector per word, each drawn
from SHAKE-256 of (seed, lower-cased word) — stable across processes, platforms and numpy versions, unlike
Python's hash() or numpy's bit streams. "red apple" and "green apple" share the "apple" vector.
Image: each mask gets the text embedding of its object's name (oracle/objects.json), plus optional per-view noise
(imitating CLIP's view inconsistency), renormalised.
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import cv2
import numpy as np

from pipeline.encoders.base import LEVELS, LevelMasks, ViewMasks, masks_to_boxes_xywh
from pipeline.errors import InputError

_WORD = re.compile(r"[^\W_]+")  # letters/digits; whitespace, punctuation and "_" split words


def hash_normal(key: str, n: int) -> np.ndarray:
    """float64 [n] standard normals from SHAKE-256(key) via Box-Muller; same values on every machine."""
    m = n + (n % 2)
    raw = np.frombuffer(hashlib.shake_256(key.encode("utf-8")).digest(8 * m), dtype="<u8")  # [m] uint64
    u = ((raw >> np.uint64(11)).astype(np.float64) + 0.5) / float(1 << 53)  # (0, 1)
    u1, u2 = u[0::2], u[1::2]
    r = np.sqrt(-2.0 * np.log(u1))
    z = np.empty(m, np.float64)
    z[0::2], z[1::2] = r * np.cos(2 * np.pi * u2), r * np.sin(2 * np.pi * u2)
    return z[:n]


def words(text: str) -> list[str]:
    """Lower-cased words of a query ("Dall-E brand" -> ["dall", "e", "brand"])."""
    return _WORD.findall(text.lower())


class OracleText:
    """TextEncoder: normalised sum of hash-seeded word vectors. A text without words gets the vector of ""."""

    def __init__(self, dim: int = 512, seed: int = 0):
        self.dim = int(dim)
        self.seed = int(seed)

    def word_vector(self, word: str) -> np.ndarray:
        """float64 [dim], N(0, 1/dim) per component (so about unit norm)."""
        return hash_normal(f"opengaff-oracle-word:{self.seed}:{word}", self.dim) / np.sqrt(self.dim)

    def encode_text(self, texts: list[str]) -> np.ndarray:
        out = np.zeros((len(texts), self.dim), np.float32)
        for i, t in enumerate(texts):
            v = sum((self.word_vector(w) for w in words(t)), start=np.zeros(self.dim))
            if not words(t) or not np.any(v):
                v = self.word_vector("")
            out[i] = v / np.linalg.norm(v)
        return out


def load_objects(path: str | Path) -> dict[int, str]:
    """oracle/objects.json -> {object id: name}."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
        objs = {int(o["id"]): str(o["name"]) for o in data["objects"]}
    except FileNotFoundError:
        raise InputError(f"oracle objects file {p} not found") from None
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise InputError(f"{p}: expected {{\"objects\": [{{\"id\": int, \"name\": str}}, ...]}} ({type(e).__name__})") from None
    if any(i <= 0 for i in objs):
        raise InputError(f"{p}: object ids must be >= 1 (0 means no object)")
    return objs


def read_id_map(path: str | Path) -> np.ndarray:
    """oracle/masks/<stem>.png -> uint16 [H,W] object ids (0 = none)."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"oracle mask {p} not found")
    ids = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if ids is None:
        raise InputError(f"oracle mask {p} is not a readable PNG")
    if ids.ndim != 2 or ids.dtype not in (np.uint16, np.uint8):
        raise InputError(f"oracle mask {p}: expected a single-channel 16-bit PNG, got {ids.dtype} {ids.shape}")
    return ids.astype(np.uint16)


def id_map_masks(ids: np.ndarray) -> LevelMasks:
    """One mask per object id present (ascending), boxes XYWH (SAM convention), score 1, object_ids set."""
    present = np.unique(ids)
    present = present[present != 0].astype(np.int32)  # [M]
    masks = ids[None, :, :] == present[:, None, None]  # [M, H, W]
    return LevelMasks(masks, masks_to_boxes_xywh(masks), np.ones(len(present), np.float32), present)


class OracleSegmenter:
    """Segmenter protocol over oracle/masks/<stem>.png; the same masks at every level."""

    def __init__(self, masks_dir: str | Path, levels: tuple[str, ...] = LEVELS):
        self.masks_dir = Path(masks_dir)
        self.levels = tuple(levels)

    def segment(self, image: np.ndarray, stem: str) -> ViewMasks:
        """Masks of view `stem`; an id map of another size is nearest-resized when the aspect ratio matches."""
        path = self.masks_dir / f"{stem}.png"
        ids = read_id_map(path)
        h, w = image.shape[:2]
        if ids.shape != (h, w):
            ih, iw = ids.shape
            if abs(ih * w - iw * h) > ih + iw:
                raise InputError(f"oracle mask {path} is {iw}x{ih}, the image is {w}x{h} (another aspect ratio)")
            ids = cv2.resize(ids, (w, h), interpolation=cv2.INTER_NEAREST)
        level = id_map_masks(ids)
        return ViewMasks({lv: level for lv in self.levels})


class OracleImage:
    """MaskEmbedder: the oracle text embedding of each mask's object name, with optional per-view noise.

    noise_std is the expected norm of the perturbation added to the unit embedding (N(0, std²/dim) per
    component), drawn from (seed, view index, object id): the same object in the same view gets the same feature
    at every level; the view changes it.
    """

    def __init__(self, objects: dict[int, str] | str | Path, text: OracleText | None = None, noise_std: float = 0.0,
                 seed: int = 0, objects_file: str = "oracle/objects.json"):
        if isinstance(objects, (str, Path)):
            objects_file = str(objects)
            objects = load_objects(objects)
        self.objects = dict(objects)
        self.objects_file = objects_file
        self.text = text if text is not None else OracleText()
        self.dim = self.text.dim
        self.noise_std = float(noise_std)
        self.seed = int(seed)
        ids = sorted(self.objects)
        emb = self.text.encode_text([self.objects[i] for i in ids])
        self._emb = {i: emb[k] for k, i in enumerate(ids)}

    def embed_objects(self, object_ids: np.ndarray, view_index: int) -> np.ndarray:
        """float32 [M, dim] unit features of the given object ids in view `view_index`; each distinct id is
        computed once (a view's levels repeat its ids) and every row depends only on its own id."""
        uniq, inv = np.unique(np.asarray(object_ids, np.int64), return_inverse=True)  # [U], [M]
        out = np.zeros((len(uniq), self.dim), np.float32)
        for k, oid in enumerate(uniq.tolist()):
            if oid not in self._emb:
                raise InputError(f"{self.objects_file}: object id {oid} of an oracle mask is not listed")
            v = self._emb[oid].astype(np.float64)
            if self.noise_std > 0:
                v = v + self.noise_std / np.sqrt(self.dim) * hash_normal(
                    f"opengaff-oracle-noise:{self.seed}:{int(view_index)}:{oid}", self.dim)
            out[k] = v / np.linalg.norm(v)
        return out[inv.reshape(-1)]  # [M, dim]

    def embed_masks(self, image: np.ndarray, level: LevelMasks, view_index: int) -> np.ndarray:
        if level.object_ids is None:
            raise ValueError("OracleImage needs masks from OracleSegmenter (LevelMasks.object_ids is None)")
        return self.embed_objects(level.object_ids, view_index)
