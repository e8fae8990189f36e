"""Segment every view at every level (SAM or oracle), resumably, and assemble the masks.zarr fields."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline.core.errors import ParamError
from pipeline.core.progress import Progress, log
from pipeline.core.resume import ItemCheckpoints
from pipeline.preprocess import maskpack
from pipeline.preprocess.encoders.base import LEVELS, ViewMasks, segmap
from pipeline.preprocess.encoders.sam import SamSettings


@dataclass(frozen=True)
class SegmentConfig:
    """`segment` namespace: backend, the levels to produce, and LangSplat's SAM settings."""

    backend: Literal["sam", "oracle"] = "sam"
    levels: tuple[str, ...] = LEVELS
    sam: SamSettings = field(default_factory=SamSettings)

    def validate(self) -> None:
        bad = [lv for lv in self.levels if lv not in LEVELS]
        if bad or not self.levels or len(set(self.levels)) != len(self.levels):
            raise ParamError(f"levels: {list(self.levels)} must be distinct names from {list(LEVELS)}")


def make_segmenter(cfg: SegmentConfig, scene_dir: Path, device):
    if cfg.backend == "oracle":
        from pipeline.preprocess.encoders.oracle import OracleSegmenter

        return OracleSegmenter(scene_dir / "oracle" / "masks", levels=cfg.levels)
    from pipeline.preprocess.encoders.sam import SamSegmenter

    return SamSegmenter(cfg.sam, device=device, levels=cfg.levels)


def segmenter_inputs(cfg: SegmentConfig, scene_dir: Path) -> list[Path]:
    """Scene files the backend reads besides views.zarr (part of the resume key): the oracle's id maps."""
    return [scene_dir / "oracle" / "masks"] if cfg.backend == "oracle" else []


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
