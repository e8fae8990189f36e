"""One 512-D language feature per mask (OpenCLIP crops or the oracle), batched across masks and views, resumable.

`make_text_encoder` is the one place a text query gets embedded, so queries and mask features always come from
the same model (the oracle's name embedding, or the same OpenCLIP checkpoint). `embed.backend` names an entry of
EMBED_BACKENDS, which says how to build its text encoder and mask embedder, which scene files it reads and what the
pre-flight checks for it; a new backend is one entry there (and its module under encoders/).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.core.errors import InputError, ParamError
from pipeline.core.params import choices
from pipeline.core.progress import Progress, log
from pipeline.core.resume import ItemCheckpoints
from pipeline.preprocess import maskpack
from pipeline.preprocess.encoders.base import (
    BatchMaskEmbedder,
    LevelMasks,
    MaskEmbedder,
    ObjectEmbedder,
    TextEncoder,
)


@dataclass(frozen=True)
class EmbedConfig:
    """`embed` namespace."""

    backend: EmbedBackendName = "open_clip"  # a name in EMBED_BACKENDS
    model: str = "ViT-B-16"
    pretrained: str = "laion2b_s34b_b88k"  # a tag in the local open_clip/HF cache, or a checkpoint file path
    batch_size: int = 256
    oracle_dim: int = 512
    oracle_noise: float = 0.0  # per-view noise of the oracle features (imitates CLIP's view inconsistency)

    def validate(self) -> None:
        if self.batch_size < 1:
            raise ParamError("batch_size: must be >= 1")
        if self.oracle_noise < 0:
            raise ParamError("oracle_noise: must be >= 0")


@dataclass(frozen=True)
class EmbedBackend:
    """What one `embed.backend` is to the pipeline."""

    text: Callable[[EmbedConfig, int, Any], TextEncoder]              # (cfg, seed, device) -> the query encoder
    masks: Callable[[EmbedConfig, Path, int, Any], MaskEmbedder]      # (cfg, scene dir, seed, device)
    inputs: Callable[[EmbedConfig, Path], list[Path]]                 # scene files it reads (the resume key)
    check: Callable[[EmbedConfig, Path], str]  # pre-flight: the report's detail line, or an InputError
    # its text encoder embeds the scene's object names exactly as its mask features: the query stage can score
    # the perfect-feature ceiling (pipeline/query/ceiling.py) on scenes with oracle/ ground truth
    ceiling: bool = False


def _clip_text(cfg: EmbedConfig, seed: int, device) -> TextEncoder:
    from pipeline.preprocess.encoders.clip import OpenClipEncoder

    return OpenClipEncoder(cfg.model, cfg.pretrained, device=device, batch_size=cfg.batch_size)


def _clip_masks(cfg: EmbedConfig, scene_dir: Path, seed: int, device) -> MaskEmbedder:
    return _clip_text(cfg, seed, device)  # one OpenClipEncoder embeds texts and mask crops


def _clip_check(cfg: EmbedConfig, scene_dir: Path) -> str:
    from pipeline.preprocess.encoders.clip import resolve_pretrained

    path, _ = resolve_pretrained(cfg.model, cfg.pretrained)
    return f"embed.backend open_clip: {cfg.model} weights {path}"


def _oracle_inputs(cfg: EmbedConfig, scene_dir: Path) -> list[Path]:
    return [scene_dir / "oracle" / "objects.json"]


def _oracle_objects(scene_dir: Path) -> Path:
    path = scene_dir / "oracle" / "objects.json"
    if not path.is_file():  # the words of pipeline.scene.lerf.read_objects (what the query stage reads)
        raise InputError(f"{path}: not found (the oracle backends need oracle/objects.json)")
    return path


def _oracle_text(cfg: EmbedConfig, seed: int, device) -> TextEncoder:
    from pipeline.preprocess.encoders.oracle import OracleText

    return OracleText(dim=cfg.oracle_dim, seed=seed)


def _oracle_masks(cfg: EmbedConfig, scene_dir: Path, seed: int, device) -> MaskEmbedder:
    from pipeline.preprocess.encoders.oracle import OracleImage

    return OracleImage(_oracle_objects(scene_dir), text=_oracle_text(cfg, seed, device), noise_std=cfg.oracle_noise,
                       seed=seed)


def _oracle_check(cfg: EmbedConfig, scene_dir: Path) -> str:
    from pipeline.preprocess.encoders.oracle import load_objects

    return f"embed.backend oracle: {len(load_objects(_oracle_objects(scene_dir)))} objects in oracle/objects.json"


EMBED_BACKENDS: dict[str, EmbedBackend] = {
    "open_clip": EmbedBackend(_clip_text, _clip_masks, lambda cfg, scene_dir: [], _clip_check),
    "oracle": EmbedBackend(_oracle_text, _oracle_masks, _oracle_inputs, _oracle_check, ceiling=True),
}
EmbedBackendName = choices(EMBED_BACKENDS)


def make_text_encoder(cfg: EmbedConfig, seed: int, device) -> TextEncoder:
    return EMBED_BACKENDS[cfg.backend].text(cfg, seed, device)


def make_mask_embedder(cfg: EmbedConfig, scene_dir: Path, seed: int, device) -> MaskEmbedder:
    return EMBED_BACKENDS[cfg.backend].masks(cfg, scene_dir, seed, device)


def embedder_inputs(cfg: EmbedConfig, scene_dir: Path) -> list[Path]:
    """Scene files the backend reads besides the stores (part of the resume key): the oracle's object names."""
    return EMBED_BACKENDS[cfg.backend].inputs(cfg, scene_dir)


def view_levels(masks_store, v: int, hw: tuple[int, int]) -> list[LevelMasks]:
    """Rebuild view v's LevelMasks (full masks, boxes, scores, oracle object ids) from masks.zarr arrays.

    Reads only view v's rows (masks.zarr is ordered by view, level, id) and their span of `bits`: whole fields
    read per level made every view cost as much as the whole scene."""
    counts, offsets = masks_store.array("counts")[v], masks_store.array("offsets")[v]  # [L], [L]
    if len(counts) == 0:
        return []
    a, b = int(offsets[0]), int(offsets[-1]) + int(counts[-1])  # view v's rows
    names = ("boxes", "scores", "bit_offset", "crop") + (("object",) if "object" in masks_store else ())
    f = {k: np.asarray(masks_store.array(k)[a:b]) for k in names}
    lo, hi = maskpack.span(f["bit_offset"], f["crop"])
    bits = np.asarray(masks_store.array("bits")[lo:hi])  # uint8 [hi - lo]
    out = []
    for li in range(len(counts)):
        r0 = int(offsets[li]) - a
        rows = slice(r0, r0 + int(counts[li]))
        m = maskpack.unpack(bits, f["bit_offset"][rows] - lo, f["crop"][rows], hw)  # bool [n, H, W]
        obj = f["object"][rows] if "object" in f else None
        out.append(LevelMasks(m, f["boxes"][rows], f["scores"][rows], obj))
    return out


def view_object_ids(objects: np.ndarray, offsets: np.ndarray, counts: np.ndarray, v: int) -> np.ndarray:
    """int32 [n] object ids of view v's rows, levels in order (what the oracle reads instead of the masks)."""
    parts = [objects[int(a):int(a) + int(n)] for a, n in zip(offsets[v], counts[v])]
    return np.concatenate(parts) if parts else np.zeros(0, np.int32)


def embed_views(images, masks_store, embedder, ckpt: ItemCheckpoints, dim: int) -> tuple[np.ndarray, int]:
    """Features [M, dim] in masks.zarr row order; views already checkpointed are not embedded again.

    An ObjectEmbedder (the oracle) gets each view's object ids straight from masks.zarr: decoding the image and
    unpacking full [H,W] masks it never looks at took most of the stage's time. A BatchMaskEmbedder (CLIP) gets
    all levels of a view at once, so their crops share full batches."""
    V, hw = images.shape[0], tuple(images.shape[1:3])
    done = 0
    if ckpt.resumed:
        log(f"[embed] resuming: {ckpt.resumed}/{V} views already done")
    todo = [v for v in range(V) if not ckpt.done(v)]
    oracle = isinstance(embedder, ObjectEmbedder)  # reads object ids and the view index, nothing else
    if oracle:
        if "object" not in masks_store:
            raise InputError(f"{masks_store.path}: field 'object' is missing (the oracle embed backend needs "
                             "masks from the oracle segment backend)")
        objects = masks_store["object"]  # int32 [M]
        offsets, counts = masks_store["offsets"], masks_store["counts"]  # [V, L], [V, L]
    with Progress(V, "embed", unit="views") as prog:
        prog.update(V - len(todo))
        for v in todo:
            if oracle:  # row for row what embed_masks gives level by level
                feats = [embedder.embed_objects(view_object_ids(objects, offsets, counts, v), v)]
            else:
                img = np.asarray(images[v])
                levels = view_levels(masks_store, v, hw)
                if isinstance(embedder, BatchMaskEmbedder):  # crops of all levels share full batches
                    feats = list(embedder.embed_many((img, lm) for lm in levels))
                else:
                    feats = [embedder.embed_masks(img, lm, v) for lm in levels]
            f = np.concatenate(feats) if feats else np.zeros((0, dim), np.float32)  # [n, dim]
            ckpt.save(v, features=f.astype(np.float32))
            done += 1
            prog.update(1)
    out = [ckpt.load(v)["features"] for v in range(V)]
    feats = np.concatenate(out) if out else np.zeros((0, dim), np.float32)
    if not np.isfinite(feats).all():
        raise InputError(f"embed: {int((~np.isfinite(feats).all(1)).sum())} feature rows are not finite")
    return feats.reshape(-1, dim), done
