"""Offline stand-ins for SAM and CLIP, driven by the scene's oracle/ ground truth.

Segmenter: one mask per object id in oracle/masks/<stem>.png (uint16, 0 = none), ascending id; there are no
granularities in an id map, so every level gets the same masks (the same LevelMasks object).
Text and image: deterministic, compositional embeddings that imitate CLIP's image-text cosine statistics under the
LERF relevancy (`OracleStats`): an image scores highest with its own name, then with a name sharing its head noun,
then a shared modifier, and generic words (the canonical negatives) sit closer to every image than an unrelated
name does, so a phrase naming nothing in the scene has relevancy < 0.5 everywhere. Word vectors come from
SHAKE-256 of (seed, lower-cased word) — stable across processes, platforms and numpy versions, unlike Python's
hash() or numpy's bit streams. Image: each mask gets the image feature of its object's name (oracle/objects.json),
plus optional per-view noise (imitating CLIP's view inconsistency), renormalised.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.core.errors import InputError
from pipeline.preprocess.encoders.base import LEVELS, LevelMasks, ViewMasks, masks_to_boxes_xywh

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


# The cosine statistics the oracle imitates: OpenCLIP ViT-B/16 image crops against raw-text prompts, as the LERF
# relevancy sees them (typical values, not a fit): a crop scores ~0.3 with its own name, ~0.2-0.25 with the
# canonical negatives ("object", "things", ...: generic words sit close to every image), less with an unrelated
# name, and in between with a name that shares a word -- more if the shared word is the head noun ("green apple"
# on a red apple) than if it is a modifier ("red mug" on a red apple). At temperature 10 the relevancy is then
# ~0.75 for the own name, ~0.5 for a shared head noun, ~0.44 for a shared modifier and ~0.38 for anything else.
@dataclass(frozen=True)
class OracleStats:
    """Target image-text cosines (see above). Every image and text vector is built from four orthogonal parts:
    a modality direction (image or text, which keeps image-image and text-text cosines high, as CLIP's modality
    gap does), a generic direction e_G shared by both, and the unit semantic vector u(name) of the words."""

    own: float = 0.34         # image of "red apple" . text "red apple"
    unrelated: float = 0.17   # image . a text sharing no word
    negative: float = 0.23    # image . a generic text ("object", "things", "stuff", "texture")
    head_weight: float = 0.4  # share of u's squared norm on the head noun (last content word)
    phrase_weight: float = 0.4  # ... on the whole phrase (only an exact match shares it)
    image_generic: float = 0.5  # image coefficient on e_G
    image_semantic: float = 0.5  # image coefficient on u(name)

    @property
    def modifier_weight(self) -> float:
        return 1.0 - self.head_weight - self.phrase_weight

    def cos(self, shared: float) -> float:
        """Image . text when u(image name) . u(text) = shared (1: exact, head_weight: head noun, 0: none)."""
        return self.unrelated + (self.own - self.unrelated) * shared


STATS = OracleStats()
GENERIC_WORDS = frozenset({"object", "objects", "thing", "things", "stuff", "texture", "textures", "item", "items"})
STOP_WORDS = frozenset({"a", "an", "the", "of", "with", "in", "on", "and", "or", "for", "to", "at", "by", "from"})


class OracleText:
    """TextEncoder imitating CLIP's cosine statistics (`OracleStats`), deterministic from (seed, words).

    u(phrase) = unit(sqrt(w_p) v[phrase] + sqrt(w_h) v[head] + sqrt(w_m / n_mod) sum v[modifier]) over the content
    words (stop words dropped; head = the last one; a one-word phrase is just v[word]), with v[.] hash-seeded
    Gaussian vectors projected off the three shared directions. Text t = c_T e_T + b e_G + g u(phrase), image
    feature f(name) = c_I e_I + beta e_G + gamma u(name): f . t = beta b + gamma g u(name).u(phrase), where b is
    larger for phrases made only of generic words (the negatives). `encode_image_names` gives the f's.
    """

    def __init__(self, dim: int = 512, seed: int = 0, stats: OracleStats = STATS):
        if dim < 8:
            raise ValueError(f"oracle dim must be >= 8, got {dim}")
        self.dim = int(dim)
        self.seed = int(seed)
        self.stats = stats
        raw = np.stack([self._hash_vec(f"axis:{k}") for k in ("image", "text", "generic")], axis=1)  # [dim, 3]
        q, _ = np.linalg.qr(raw)
        self.e_img, self.e_txt, self.e_gen = q[:, 0], q[:, 1], q[:, 2]  # orthonormal [dim] each
        s = stats
        self.beta, self.gamma = s.image_generic, s.image_semantic
        self.b_obj, self.b_neg = s.unrelated / self.beta, s.negative / self.beta
        self.g = (s.own - s.unrelated) / self.gamma
        for b in (self.b_obj, self.b_neg):
            if b * b + self.g * self.g >= 1 or self.beta ** 2 + self.gamma ** 2 >= 1:
                raise ValueError("OracleStats: the target cosines do not fit in unit vectors")

    def _hash_vec(self, key: str) -> np.ndarray:
        return hash_normal(f"opengaff-oracle-word:{self.seed}:{key}", self.dim) / np.sqrt(self.dim)

    def word_vector(self, word: str) -> np.ndarray:
        """float64 [dim], N(0, 1/dim) per component (so about unit norm), off the three shared directions."""
        v = self._hash_vec(word)
        for e in (self.e_img, self.e_txt, self.e_gen):
            v = v - (v @ e) * e
        return v

    def semantic(self, text: str) -> np.ndarray:
        """u(text): unit float64 [dim] (see the class docstring)."""
        ws = words(text)
        content = [w for w in ws if w not in STOP_WORDS] or ws
        if not content:
            return _unit(self.word_vector(""))
        if len(content) == 1:
            return _unit(self.word_vector(content[0]))
        s = self.stats
        head, mods = content[-1], content[:-1]
        v = np.sqrt(s.phrase_weight) * _unit(self.word_vector("phrase:" + " ".join(content)))
        v = v + np.sqrt(s.head_weight) * _unit(self.word_vector(head))
        for m in mods:
            v = v + np.sqrt(s.modifier_weight / len(mods)) * _unit(self.word_vector(m))
        return _unit(v)

    def is_generic(self, text: str) -> bool:
        ws = [w for w in words(text) if w not in STOP_WORDS]
        return bool(ws) and all(w in GENERIC_WORDS for w in ws)

    def encode_text(self, texts: list[str]) -> np.ndarray:
        out = np.zeros((len(texts), self.dim), np.float32)
        for i, t in enumerate(texts):
            b = self.b_neg if self.is_generic(t) else self.b_obj
            c = np.sqrt(1.0 - b * b - self.g * self.g)
            out[i] = _unit(c * self.e_txt + b * self.e_gen + self.g * self.semantic(t))
        return out

    def encode_image_names(self, names: list[str | None]) -> np.ndarray:
        """Image features f(name) [len, dim] float32; None = a region showing no object (no semantic part)."""
        out = np.zeros((len(names), self.dim), np.float32)
        c = np.sqrt(1.0 - self.beta ** 2 - self.gamma ** 2)
        for i, n in enumerate(names):
            if n is None:
                out[i] = _unit(c * self.e_img + self.beta * self.e_gen)
            else:
                out[i] = _unit(c * self.e_img + self.beta * self.e_gen + self.gamma * self.semantic(n))
        return out


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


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
    with open(p, "rb") as f:
        head = f.read(33)
    if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
        depth, colour = head[24], head[25]  # IHDR bit depth and colour type (0 = greyscale)
        if colour != 0 or depth not in (8, 16):
            kind = {0: "greyscale", 2: "RGB", 3: "palette", 4: "greyscale+alpha", 6: "RGBA"}.get(colour, "?")
            raise InputError(f"oracle mask {p}: a {depth}-bit {kind} PNG; expected a single-channel 16-bit (or "
                             "8-bit) greyscale PNG of object ids (a lower depth or a palette would change the ids)")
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
        emb = self.text.encode_image_names([self.objects[i] for i in ids])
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
