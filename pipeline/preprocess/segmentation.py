"""Segment every view at every level (SAM or oracle), resumably, and assemble the masks.zarr fields.

`segment.backend` names an entry of SEGMENT_BACKENDS, which says how to build that segmenter, which scene files it
reads and what the pre-flight checks for it; a new backend is one entry there (and its module under encoders/).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.core.errors import InputError, ParamError
from pipeline.core.params import choices
from pipeline.core.progress import Progress, log
from pipeline.core.resume import ItemCheckpoints
from pipeline.preprocess import maskpack
from pipeline.preprocess.encoders.base import LEVELS, Segmenter, ViewMasks, segmap
from pipeline.preprocess.encoders.sam import SamSettings


@dataclass(frozen=True)
class SegmentConfig:
    """`segment` namespace: backend, the levels to produce, and LangSplat's SAM settings."""

    backend: SegmentBackendName = "sam"  # a name in SEGMENT_BACKENDS
    levels: tuple[str, ...] = LEVELS
    sam: SamSettings = field(default_factory=SamSettings)

    def validate(self) -> None:
        bad = [lv for lv in self.levels if lv not in LEVELS]
        if bad or not self.levels or len(set(self.levels)) != len(self.levels):
            raise ParamError(f"levels: {list(self.levels)} must be distinct names from {list(LEVELS)}")


@dataclass(frozen=True)
class SegmentBackend:
    """What one `segment.backend` is to the pipeline."""

    make: Callable[[SegmentConfig, Path, Any], Segmenter]  # (cfg, scene dir, device) -> the segmenter
    inputs: Callable[[SegmentConfig, Path], list[Path]]    # scene files it reads besides views.zarr (resume key)
    # pre-flight: (cfg, scene dir, view names or None where import has not listed them yet) -> the report's detail
    # line, or an InputError saying what is missing
    check: Callable[[SegmentConfig, Path, list[str] | None], str]
    object_ids: bool = False  # its masks carry object ids (masks.zarr's optional `object` field)


def _sam_make(cfg: SegmentConfig, scene_dir: Path, device) -> Segmenter:
    from pipeline.preprocess.encoders.sam import SamSegmenter

    return SamSegmenter(cfg.sam, device=device, levels=cfg.levels)


def _sam_check(cfg: SegmentConfig, scene_dir: Path, names: list[str] | None) -> str:
    ckpt = Path(cfg.sam.checkpoint) if cfg.sam.checkpoint else None
    if ckpt is None or not ckpt.is_file():
        from pipeline.preprocess.encoders.sam import SAM_CHECKPOINTS, SAM_URL

        want = SAM_CHECKPOINTS.get(cfg.sam.model_type, "the SAM checkpoint")
        where = f"SAM checkpoint {ckpt} not found: place {want} ({SAM_URL}{want}) there" if ckpt else (
            f"no SAM checkpoint given: set segment.sam.checkpoint to {want} ({SAM_URL}{want})")
        raise InputError(f"{where}, or use a profile with segment.backend: oracle (own_oracle)")
    return f"segment.backend sam: {cfg.sam.model_type} checkpoint {ckpt}"


def _oracle_masks(scene_dir: Path) -> Path:
    return scene_dir / "oracle" / "masks"


def _oracle_make(cfg: SegmentConfig, scene_dir: Path, device) -> Segmenter:
    from pipeline.preprocess.encoders.oracle import OracleSegmenter

    return OracleSegmenter(_oracle_masks(scene_dir), levels=cfg.levels)


def _oracle_check(cfg: SegmentConfig, scene_dir: Path, names: list[str] | None) -> str:
    d = _oracle_masks(scene_dir)
    if names is None:
        if not d.is_dir():
            raise InputError(f"{d}: not found (segment.backend: oracle)")
        return f"segment.backend oracle: {d}"
    missing = [n for n in names if not (d / f"{Path(n).stem}.png").is_file()]
    if not d.is_dir() or missing:
        raise InputError(f"{d / (Path(missing[0]).stem + '.png') if missing else d}: oracle mask missing "
                         f"(segment.backend: oracle needs oracle/masks/<stem>.png per view)")
    return f"segment.backend oracle: {len(names)} masks in {d}"


SEGMENT_BACKENDS: dict[str, SegmentBackend] = {
    "sam": SegmentBackend(_sam_make, lambda cfg, scene_dir: [], _sam_check),
    "oracle": SegmentBackend(_oracle_make, lambda cfg, scene_dir: [_oracle_masks(scene_dir)], _oracle_check,
                             object_ids=True),
}
SegmentBackendName = choices(SEGMENT_BACKENDS)


def make_segmenter(cfg: SegmentConfig, scene_dir: Path, device) -> Segmenter:
    return SEGMENT_BACKENDS[cfg.backend].make(cfg, scene_dir, device)


def segmenter_inputs(cfg: SegmentConfig, scene_dir: Path) -> list[Path]:
    """Scene files the backend reads besides views.zarr (part of the resume key): the oracle's id maps."""
    return SEGMENT_BACKENDS[cfg.backend].inputs(cfg, scene_dir)


def _view_record(vm: ViewMasks, levels: tuple[str, ...], hw: tuple[int, int]) -> dict[str, np.ndarray]:
    """One view's masks flattened over levels (level-major), as a checkpoint record."""
    segs, boxes, scores, lev, objs, masks = [], [], [], [], [], []
    for li, lv in enumerate(levels):
        lm = vm.levels[lv]
        segs.append(segmap(lm))
        boxes.append(lm.boxes)
        scores.append(lm.scores)
        lev.append(np.full(len(lm), li, np.int32))
        objs.append(lm.object_ids if lm.object_ids is not None else np.full(len(lm), -1, np.int32))
        masks.append(lm.masks)
    allm = np.concatenate(masks) if masks else np.zeros((0, *hw), bool)
    bits, off, crops = maskpack.pack(allm)
    return {"seg": np.stack(segs).astype(np.int32), "boxes": np.concatenate(boxes).astype(np.float32),
            "scores": np.concatenate(scores).astype(np.float32), "level": np.concatenate(lev),
            "object": np.concatenate(objs).astype(np.int32), "bits": bits, "bit_offset": off, "crop": crops}


@dataclass
class SegmentResult:
    """Fields of masks.zarr, except `seg`, which is written view by view."""

    offsets: np.ndarray  # [V, L] int64
    counts: np.ndarray  # [V, L] int32
    boxes: np.ndarray  # [M, 4]
    scores: np.ndarray
    view: np.ndarray
    level: np.ndarray
    mask: np.ndarray
    object: np.ndarray
    bits: np.ndarray
    bit_offset: np.ndarray
    crop: np.ndarray
    work_done: int  # views segmented in this run (the rest came from checkpoints)


def segment_views(images, names: list[str], cfg: SegmentConfig, segmenter, ckpt: ItemCheckpoints,
                  write_seg) -> SegmentResult:
    """Segment each view (skipping views already checkpointed) and call `write_seg(v, seg [L,H,W])`."""
    V, L = len(names), len(cfg.levels)
    hw = tuple(images.shape[1:3])
    done = 0
    if ckpt.resumed:
        log(f"[segment] resuming: {ckpt.resumed}/{V} views already done")
    with Progress(V, "segment", unit="views") as prog:
        for v in range(V):
            if not ckpt.done(v):
                stem = Path(names[v]).stem
                ckpt.save(v, **_view_record(segmenter.segment(np.asarray(images[v]), stem), cfg.levels, hw))
                done += 1
            prog.update(1)
    parts = {k: [] for k in ("boxes", "scores", "level", "object", "crop", "view", "mask", "bit_offset", "bits")}
    counts = np.zeros((V, L), np.int32)
    bitpos = 0
    for v in range(V):
        r = ckpt.load(v)
        write_seg(v, r["seg"])
        for k in ("boxes", "scores", "level", "object", "crop"):
            parts[k].append(r[k])
        parts["view"].append(np.full(len(r["level"]), v, np.int32))
        parts["mask"].append(np.concatenate([np.arange((r["level"] == li).sum(), dtype=np.int32) for li in range(L)]))
        parts["bit_offset"].append(r["bit_offset"] + bitpos)
        parts["bits"].append(r["bits"])
        bitpos += len(r["bits"])
        counts[v] = np.bincount(r["level"], minlength=L)
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    offsets = np.concatenate([[0], np.cumsum(counts.ravel())[:-1]]).reshape(V, L).astype(np.int64)
    return SegmentResult(offsets, counts, cat["boxes"].reshape(-1, 4), cat["scores"], cat["view"], cat["level"],
                         cat["mask"], cat["object"], cat["bits"], cat["bit_offset"], cat["crop"].reshape(-1, 4), done)
