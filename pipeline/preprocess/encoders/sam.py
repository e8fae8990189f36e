"""LangSplat's multi-level SAM masks, built on segment-anything 1.0's public parts (no fork).

LangSplat's fork of SamAutomaticMaskGenerator splits the [B,3,H,W] multimask logits of each point batch into
four streams: s = output 0, m = 1, l = 2 and default = all three flattened (= stock SAM), and runs SAM's whole
filter chain on each stream independently: predicted-IoU and stability thresholds, boxes, near-crop-edge drop,
per-crop box NMS, cross-crop box NMS (score 1/crop area), small-region post-processing. We do the same, with two
savings that do not change results: the per-mask filters run once on the flattened batch (they are elementwise)
and the small-region clean-up of a mask shared by two streams is computed once. Then LangSplat's extra mask NMS
(`nms.py`) runs per level. An image where nothing passes gives empty levels (LangSplat crashed).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from segment_anything import SamPredictor, sam_model_registry
from segment_anything.modeling import Sam
from segment_anything.utils.amg import (
    batch_iterator,
    batched_mask_to_box,
    build_all_layer_point_grids,
    calculate_stability_score,
    generate_crop_boxes,
    is_box_near_crop_edge,
    mask_to_rle_pytorch,
    remove_small_regions,
    rle_to_mask,
    uncrop_boxes_xyxy,
    uncrop_masks,
    uncrop_points,
)
from torchvision.ops.boxes import batched_nms, box_area

from pipeline.core.errors import InputError, ParamError
from pipeline.preprocess.encoders.base import LEVELS, LevelMasks, ViewMasks, resolve_device
from pipeline.preprocess.encoders.nms import langsplat_mask_nms

SAM_CHECKPOINTS = {"vit_h": "sam_vit_h_4b8939.pth", "vit_l": "sam_vit_l_0b3195.pth", "vit_b": "sam_vit_b_01ec64.pth"}
SAM_URL = "https://dl.fbaipublicfiles.com/segment_anything/"
_STREAM_INDEX = {"s": 0, "m": 1, "l": 2}  # multimask output index of each granularity


@dataclass(frozen=True)
class SamSettings:
    """LangSplat's generator settings (preprocess.py); the rest are SamAutomaticMaskGenerator defaults."""

    model_type: str = "vit_h"
    checkpoint: str | None = None
    points_per_side: int = 32
    points_per_batch: int = 64
    pred_iou_thresh: float = 0.7
    stability_score_thresh: float = 0.85
    stability_score_offset: float = 1.0
    box_nms_thresh: float = 0.7
    crop_n_layers: int = 1
    crop_nms_thresh: float = 0.7
    crop_overlap_ratio: float = 512 / 1500
    crop_n_points_downscale_factor: int = 1
    min_mask_region_area: int = 100
    nms_iou: float = 0.8
    nms_score: float = 0.7
    nms_inner: float = 0.5

    def __post_init__(self) -> None:
        if self.model_type not in SAM_CHECKPOINTS:
            raise ParamError(f"SamSettings.model_type: {self.model_type!r} is not one of {sorted(SAM_CHECKPOINTS)}")
        for name in ("points_per_side", "points_per_batch", "crop_n_points_downscale_factor"):
            if int(getattr(self, name)) < 1:
                raise ParamError(f"SamSettings.{name}: must be >= 1, got {getattr(self, name)}")
        for name in ("crop_n_layers", "min_mask_region_area"):
            if int(getattr(self, name)) < 0:
                raise ParamError(f"SamSettings.{name}: must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class SamRecords:
    """One stream's masks after SAM's own filtering (before LangSplat's NMS), in SAM's output order."""

    masks: np.ndarray  # bool [K, H, W]
    boxes: np.ndarray  # float32 [K, 4] XYWH (SAM convention)
    predicted_iou: np.ndarray  # float32 [K]
    stability_score: np.ndarray  # float32 [K]
    point_coords: np.ndarray  # float64 [K, 2] (x, y) in the image
    crop_boxes: np.ndarray  # int64 [K, 4] XYWH


def mask_box(mask: np.ndarray) -> np.ndarray:
    """XYXY box (inclusive max) of one [H, W] bool mask, [0, 0, 0, 0] when empty: segment-anything's
    batched_mask_to_box for a single mask, without stacking every full-resolution mask into one tensor."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if len(rows) == 0:
        return np.zeros(4, np.int64)
    return np.array([cols[0], rows[0], cols[-1], rows[-1]], np.int64)


def _cleanup_workers() -> int:
    """Threads for SAM's small-region clean-up: OPENGAFF_CLEANUP_THREADS, else the CPU count (at most 16)."""
    env = os.environ.get("OPENGAFF_CLEANUP_THREADS", "")
    return max(1, int(env)) if env.isdigit() else min(16, os.cpu_count() or 1)


def langsplat_size(width: int, height: int, resolution: int = -1) -> tuple[int, int]:
    """(w, h) after LangSplat's rule: -1 -> images taller than 1080 become 1080 tall; r > 0 -> r wide."""
    if resolution == -1:
        scale = height / 1080 if height > 1080 else 1.0
    elif resolution > 0:
        scale = width / resolution
    else:
        raise ParamError(f"resolution: must be -1 or > 0, got {resolution}")
    scale = float(scale)
    return int(width / scale), int(height / scale)


def langsplat_resize(image: np.ndarray, resolution: int = -1) -> np.ndarray:
    """uint8 [H,W,3] resized as LangSplat's preprocess.py does (cv2 bilinear); unchanged size -> same pixels."""
    h, w = image.shape[:2]
    size = langsplat_size(w, h, resolution)
    if size == (w, h):
        return image
    return cv2.resize(image, size)


def load_sam(model_type: str, checkpoint: str | Path | None, device: str | torch.device | None = None) -> Sam:
    """Build a SAM of `model_type` and load its weights with weights_only=True (never arbitrary pickles)."""
    if model_type not in SAM_CHECKPOINTS:
        raise ParamError(f"model_type: {model_type!r} is not one of {sorted(SAM_CHECKPOINTS)}")
    expected = SAM_CHECKPOINTS[model_type]
    if checkpoint is None:
        raise InputError(f"checkpoint: no SAM checkpoint given; download {expected} ({SAM_URL}{expected}) "
                         f"and pass its path")
    path = Path(checkpoint)
    if not path.is_file():
        raise InputError(f"SAM checkpoint {path} not found: place {expected} (SAM {model_type}, "
                         f"{SAM_URL}{expected}) at {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # corrupt zip/pickle, truncated file, or a pickle needing arbitrary code
        raise InputError(f"SAM checkpoint {path} cannot be read as a weights-only torch state dict "
                         f"({type(e).__name__}); replace it with {expected}") from None
    if not isinstance(state, dict):
        raise InputError(f"SAM checkpoint {path} holds a {type(state).__name__}, not a state dict; expected {expected}")
    sam = sam_model_registry[model_type](checkpoint=None)
    try:
        sam.load_state_dict(state)
    except RuntimeError:
        raise InputError(f"SAM checkpoint {path} does not fit model_type {model_type} (expected {expected})") from None
    return sam.to(resolve_device(device)).eval()


@dataclass
class _Pool:
    """Every candidate mask of one image that passed SAM's per-mask filters, shared by all streams."""

    rles: list[dict]
    boxes: list[torch.Tensor]  # per crop: [k, 4] xyxy in the image frame
    iou: list[torch.Tensor]  # [k]
    stab: list[torch.Tensor]  # [k]
    points: list[torch.Tensor]  # [k, 2]
    crops: list[torch.Tensor]  # [k, 4] xyxy crop box, int64
    n: int = 0


class SamSegmenter:
    """Segmenter protocol: LangSplat multi-level masks of one RGB view, for `levels` (segment.levels)."""

    def __init__(self, settings: SamSettings, sam: Sam | None = None, device: str | torch.device | None = None,
                 levels: tuple[str, ...] = LEVELS):
        bad = [lv for lv in levels if lv not in LEVELS]
        if bad or not levels or len(set(levels)) != len(levels):
            raise ParamError(f"SamSegmenter levels: {list(levels)} must be distinct names from {list(LEVELS)}")
        self.settings = settings
        self.levels = tuple(levels)
        self.device = resolve_device(device)
        if sam is None:
            sam = load_sam(settings.model_type, settings.checkpoint, self.device)
        self.sam = sam.to(self.device).eval()
        self.predictor = SamPredictor(self.sam)
        self.point_grids = build_all_layer_point_grids(settings.points_per_side, settings.crop_n_layers,
                                                       settings.crop_n_points_downscale_factor)

    # -- SAM's automatic mask generation, per stream -------------------------------------------------------------
    def _process_batch(self, points: np.ndarray, im_size: tuple[int, int], crop_box: list[int],
                       orig_size: tuple[int, int]) -> tuple:
        """SAM's _process_batch on the flattened [B*3] masks, keeping each mask's stream (multimask index)."""
        st = self.settings
        orig_h, orig_w = orig_size
        pts = self.predictor.transform.apply_coords(points, im_size)
        in_points = torch.as_tensor(pts, device=self.predictor.device)
        in_labels = torch.ones(in_points.shape[0], dtype=torch.int, device=in_points.device)
        logits, iou_preds, _ = self.predictor.predict_torch(in_points[:, None, :], in_labels[:, None],
                                                            multimask_output=True, return_logits=True)
        b, k = iou_preds.shape  # [B, 3]
        masks = logits.flatten(0, 1)  # [B*3, h, w] logits
        iou = iou_preds.flatten(0, 1)  # [B*3]
        stream = torch.arange(k, device=masks.device).repeat(b)  # [B*3] 0,1,2,0,1,2,...
        pts_t = torch.as_tensor(points.repeat(k, axis=0))  # [B*3, 2]
        if st.pred_iou_thresh > 0.0:
            keep = iou > st.pred_iou_thresh
            masks, iou, stream, pts_t = masks[keep], iou[keep], stream[keep], pts_t[keep.cpu()]
        stab = calculate_stability_score(masks, self.sam.mask_threshold, st.stability_score_offset)
        if st.stability_score_thresh > 0.0:
            keep = stab >= st.stability_score_thresh
            masks, iou, stream, pts_t, stab = masks[keep], iou[keep], stream[keep], pts_t[keep.cpu()], stab[keep]
        binary = masks > self.sam.mask_threshold  # [n, h, w]
        boxes = batched_mask_to_box(binary)  # [n, 4] xyxy, crop frame
        keep = ~is_box_near_crop_edge(boxes, crop_box, [0, 0, orig_w, orig_h])
        binary, boxes, iou, stream, pts_t, stab = (binary[keep], boxes[keep], iou[keep], stream[keep],
                                                   pts_t[keep.cpu()], stab[keep])
        rles = mask_to_rle_pytorch(uncrop_masks(binary, crop_box, orig_h, orig_w))
        return rles, boxes, iou, stab, stream, pts_t

    def _process_crop(self, image: np.ndarray, crop_box: list[int], layer_idx: int, pool: _Pool,
                      ids: dict[str, list[torch.Tensor]]) -> None:
        """Adds the crop's candidates to the pool and, per stream, the pool ids that survive the crop's box NMS."""
        x0, y0, x1, y1 = crop_box
        cropped = image[y0:y1, x0:x1, :]
        im_size = cropped.shape[:2]
        self.predictor.set_image(cropped)
        points_for_image = self.point_grids[layer_idx] * np.array(im_size)[None, ::-1]
        parts = [self._process_batch(p, im_size, crop_box, image.shape[:2])
                 for (p,) in batch_iterator(self.settings.points_per_batch, points_for_image)]
        self.predictor.reset_image()
        rles = [r for part in parts for r in part[0]]
        boxes, iou, stab, stream, pts = (torch.cat([part[i] for part in parts]) for i in range(1, 6))
        for level in ids:
            sel = (torch.arange(len(rles), device=stream.device) if level == "default"
                   else torch.nonzero(stream == _STREAM_INDEX[level]).squeeze(1))  # [k_s] crop-local ids
            keep = batched_nms(boxes[sel].float(), iou[sel], torch.zeros_like(iou[sel]),
                               iou_threshold=self.settings.box_nms_thresh)
            ids[level].append((sel[keep] + pool.n).cpu())
        pool.rles += rles
        pool.boxes.append(uncrop_boxes_xyxy(boxes, crop_box))
        pool.iou.append(iou)
        pool.stab.append(stab)
        pool.points.append(uncrop_points(pts, crop_box))
        pool.crops.append(torch.tensor([crop_box] * len(rles), dtype=torch.int64).reshape(-1, 4))
        pool.n += len(rles)

    def _postprocess(self, order: list[int], rles: list[dict],
                     masks: dict[int, tuple[np.ndarray, bool, np.ndarray]]) -> list[tuple[int, bool]]:
        """SAM's postprocess_small_regions on one stream: (pool id, changed) of the masks kept, in NMS order.
        `masks` caches pool id -> (cleaned mask, changed, its box) across streams."""
        st = self.settings

        def clean(i: int) -> tuple[np.ndarray, bool, np.ndarray]:
            m = rle_to_mask(rles[i])
            m, ch1 = remove_small_regions(m, st.min_mask_region_area, mode="holes")
            m, ch2 = remove_small_regions(m, st.min_mask_region_area, mode="islands")
            return m, ch1 or ch2, mask_box(m)

        # per-mask cv2 connected components on full-resolution masks: the CPU-bound part of segmentation
        # (13 s for 900 masks on the H100 machine's CPU, bench/preprocess `post`); cv2 releases the GIL, so
        # threads run masks in parallel; each mask's result is the same function of its RLE, in the same order
        todo = [i for i in dict.fromkeys(order) if i not in masks]
        workers = min(len(todo), _cleanup_workers())
        if workers > 1:
            with ThreadPoolExecutor(workers) as ex:
                masks.update(zip(todo, ex.map(clean, todo)))
        else:
            masks.update((i, clean(i)) for i in todo)
        new = [masks[i] for i in order]
        boxes = torch.as_tensor(np.stack([b for _, _, b in new]).reshape(-1, 4))  # [K, 4] (no [K, H, W] stack)
        scores = torch.as_tensor([float(not ch) for _, ch, _ in new])
        keep = batched_nms(boxes.float(), scores, torch.zeros(len(boxes)),
                           iou_threshold=max(st.box_nms_thresh, st.crop_nms_thresh))
        return [(order[int(j)], new[int(j)][1]) for j in keep]

    @torch.no_grad()
    def generate_streams(self, image: np.ndarray) -> dict[str, SamRecords]:
        """SAM's automatic masks of every configured stream (= level), before LangSplat's mask NMS."""
        st = self.settings
        h, w = image.shape[:2]
        crop_boxes, layer_idxs = generate_crop_boxes((h, w), st.crop_n_layers, st.crop_overlap_ratio)
        pool = _Pool([], [], [], [], [], [])
        ids: dict[str, list[torch.Tensor]] = {lv: [] for lv in self.levels}
        for crop_box, layer_idx in zip(crop_boxes, layer_idxs):
            self._process_crop(image, crop_box, layer_idx, pool, ids)
        boxes = torch.cat(pool.boxes)  # [P, 4] xyxy (device)
        iou, stab = torch.cat(pool.iou), torch.cat(pool.stab)  # [P]
        points, crops = torch.cat(pool.points), torch.cat(pool.crops)  # [P, 2], [P, 4]
        cache: dict[int, tuple[np.ndarray, bool]] = {}
        out: dict[str, SamRecords] = {}
        for level in self.levels:
            sel = torch.cat(ids[level])  # [K] pool ids, crop after crop, NMS order inside a crop
            if len(crop_boxes) > 1 and sel.numel() > 0:
                scores = (1 / box_area(crops[sel])).to(boxes.device)
                keep = batched_nms(boxes[sel.to(boxes.device)].float(), scores, torch.zeros_like(scores),
                                   iou_threshold=st.crop_nms_thresh)
                sel = sel[keep.cpu()]
            order = [int(i) for i in sel]
            if st.min_mask_region_area > 0 and order:
                kept = self._postprocess(order, pool.rles, cache)
                ms = [cache[i][0] for i, _ in kept]
                bx = [torch.as_tensor(cache[i][2]) if ch else boxes[i].cpu() for i, ch in kept]
                order = [i for i, _ in kept]
            else:
                ms = [rle_to_mask(pool.rles[i]) for i in order]
                bx = [boxes[i].cpu() for i in order]
            out[level] = _records(ms, bx, order, iou, stab, points, crops, h, w)
        return out

    # -- LangSplat's levels ----------------------------------------------------------------------------------------
    def masks_from_streams(self, streams: dict[str, SamRecords]) -> ViewMasks:
        """LangSplat's masks_update: mask NMS per level (score = stability * predicted IoU, in float64)."""
        st = self.settings
        levels = {}
        for level, rec in streams.items():
            scores = rec.stability_score.astype(np.float64) * rec.predicted_iou.astype(np.float64)  # [K]
            keep = langsplat_mask_nms(rec.masks, scores, st.nms_iou, st.nms_score, st.nms_inner, device=self.device)
            levels[level] = LevelMasks(np.ascontiguousarray(rec.masks[keep]), rec.boxes[keep],
                                       scores[keep].astype(np.float32))
        return ViewMasks(levels)

    def segment(self, image: np.ndarray, stem: str = "") -> ViewMasks:
        """Segmenter protocol. image uint8 [H,W,3] RGB (already resized with `langsplat_resize` if wanted)."""
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise InputError(f"image {stem}: expected uint8 [H,W,3] RGB, got {image.dtype} {image.shape}")
        return self.masks_from_streams(self.generate_streams(image))


def _records(ms: list[np.ndarray], bx: list[torch.Tensor], order: list[int], iou: torch.Tensor, stab: torch.Tensor,
             points: torch.Tensor, crops: torch.Tensor, h: int, w: int) -> SamRecords:
    """Gathers one stream's kept masks into numpy arrays (boxes XYXY -> XYWH as SAM's box_xyxy_to_xywh)."""
    if not order:
        return SamRecords(np.zeros((0, h, w), bool), np.zeros((0, 4), np.float32), np.zeros((0,), np.float32),
                          np.zeros((0,), np.float32), np.zeros((0, 2), np.float64), np.zeros((0, 4), np.int64))
    idx = torch.as_tensor(order)
    xyxy = torch.stack([b.reshape(4).to(torch.float32) for b in bx])  # [K, 4]
    xywh = torch.cat([xyxy[:, :2], xyxy[:, 2:] - xyxy[:, :2]], dim=1)
    cb = crops[idx]
    cb = torch.cat([cb[:, :2], cb[:, 2:] - cb[:, :2]], dim=1)
    return SamRecords(np.stack(ms).astype(bool), xywh.numpy(), iou[idx.to(iou.device)].cpu().numpy().astype(np.float32),
                      stab[idx.to(stab.device)].cpu().numpy().astype(np.float32),
                      points[idx].cpu().numpy().astype(np.float64), cb.numpy())
