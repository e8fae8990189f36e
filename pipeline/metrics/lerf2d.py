"""LERF-OVS 2D mIoU and localization accuracy, computed as LangSplat (V1) / LangSplatV2 compute them.

Per (frame, query), per level (reference/langsplat_protocol.md §3.3-3.5):
  segmentation: r <- 0.5*(box(r) + r); n = (r - min)/(max(r - min) + 1e-9); pred = clip(2n - 1, 0, 1) > 0.4;
                clean-up (V1: 7x7 mode filter with its edge quirk; V2: 7x7 mean > 0.5); IoU with the GT mask;
                the level kept is argmax over levels of max(smoothed r) (not the best IoU).
  localization: box(r) of the *unmixed* map; candidates = every pixel equal to its max; level = argmax of the maxima;
                hit when any candidate lies in any GT box of the category (edges inclusive).
Box filter: V1 cv2.filter2D with a 30x30 ones/900 kernel (default anchor (15, 15), BORDER_REFLECT_101);
V2 avg-pool 29x29, stride 1, padding 14, count_include_pad=False. Float32 throughout, like the peers.
What differs between the two (box filter, clean-up, IoU dtype) is one `Protocol2D` entry of PROTOCOLS each.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from pipeline.core.errors import InputError
from pipeline.core.params import choices
from pipeline.scene.labels import CategoryGT, FrameLabels

MASK_THRESH = 0.4  # --mask_thresh in both eval.sh and eval_lerf.sh


def _as_f32(x: np.ndarray | torch.Tensor) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.ascontiguousarray(x, dtype=np.float32)


# ---------------------------------------------------------------------------------------------- filters

_V1_KERNEL = np.ones((30, 30), dtype=np.float64) / 900.0  # float64 kernel as np.ones(...)/scale**2 in LangSplat


def box_filter_v1(r: np.ndarray) -> np.ndarray:
    """cv2.filter2D, 30x30 ones/900, default anchor (15, 15): float32 [H, W] -> float32 [H, W]."""
    return cv2.filter2D(_as_f32(r), -1, _V1_KERNEL)  # BORDER_DEFAULT = BORDER_REFLECT_101


def box_filter_v1_reference(r: np.ndarray) -> np.ndarray:
    """Window-by-window float64 mean (slow, obvious): reflect-101 30x30, rows y-15..y+14."""
    r = np.asarray(r, dtype=np.float64)
    h, w = r.shape
    out = np.empty((h, w), dtype=np.float64)
    p = np.pad(r, ((15, 14), (15, 14)), mode="reflect")  # numpy "reflect" == OpenCV REFLECT_101
    for y in range(h):
        for x in range(w):
            out[y, x] = p[y:y + 30, x:x + 30].mean()
    return out


def box_filter_v2(r: np.ndarray) -> np.ndarray:
    """avg-pool 29x29, stride 1, padding 14, count_include_pad=False: float32 [H, W] -> float32 [H, W]."""
    t = torch.from_numpy(_as_f32(r))[None, None]                                   # [1, 1, H, W]
    out = F.avg_pool2d(t, kernel_size=29, stride=1, padding=14, count_include_pad=False)
    return out[0, 0].numpy()


def box_filter_v2_reference(r: np.ndarray) -> np.ndarray:
    """Window-by-window float64 mean (slow, obvious): the 29x29 window clipped to the image."""
    r = np.asarray(r, dtype=np.float64)
    h, w = r.shape
    out = np.empty((h, w), dtype=np.float64)
    for y in range(h):
        for x in range(w):
            out[y, x] = r[max(0, y - 14):y + 15, max(0, x - 14):x + 15].mean()
    return out


def mode_filter_v1(mask: np.ndarray) -> np.ndarray:
    """LangSplat eval/utils.py smooth(), vectorised: 7x7 majority with ties -> 0.

    The window of pixel (i, j) is rows max(0, i-3) : min(i+4, h-1), cols likewise, so the last row and column of
    the image never vote (the peers' off-by-one). An empty window (h or w == 1) gives 0 where the peers would crash.
    """
    m = (np.asarray(mask) != 0).astype(np.int64)
    h, w = m.shape
    core = m[:h - 1, :w - 1]                                                      # [h-1, w-1] the voting pixels
    s = np.zeros((h, w), dtype=np.int64)                                          # s[i, j] = core[:i, :j].sum()
    s[1:, 1:] = core.cumsum(0).cumsum(1)
    r0 = np.maximum(np.arange(h) - 3, 0)[:, None]                                 # [h, 1]
    r1 = np.minimum(np.arange(h) + 4, h - 1)[:, None]
    c0 = np.maximum(np.arange(w) - 3, 0)[None, :]                                 # [1, w]
    c1 = np.minimum(np.arange(w) + 4, w - 1)[None, :]
    ones = s[r1, c1] - s[r0, c1] - s[r1, c0] + s[r0, c0]                          # [h, w]
    size = (r1 - r0) * (c1 - c0)                                                  # [h, w]
    return 2 * ones > size


def mode_filter_v1_reference(mask: np.ndarray) -> np.ndarray:
    """The peers' per-pixel loop, kept verbatim in meaning (empty window -> 0 instead of a crash)."""
    m = (np.asarray(mask) != 0).astype(np.uint8)
    h, w = m.shape
    out = m.copy()
    scale = 3
    for i in range(h):
        for j in range(w):
            square = m[max(0, i - scale):min(i + scale + 1, h - 1), max(0, j - scale):min(j + scale + 1, w - 1)]
            counts = np.bincount(square.reshape(-1))
            out[i, j] = np.argmax(counts) if counts.size else 0
    return out.astype(bool)


def mean_filter_v2(mask: np.ndarray) -> np.ndarray:
    """LangSplatV2 smooth_cuda: 7x7 avg-pool (padding 3, count_include_pad=False) > 0.5."""
    t = torch.from_numpy((np.asarray(mask) != 0).astype(np.float32))[None, None]   # [1, 1, H, W]
    avg = F.avg_pool2d(t, kernel_size=7, stride=1, padding=3, count_include_pad=False)
    return (avg > 0.5)[0, 0].numpy()


# ---------------------------------------------------------------------------------------------- protocols

@dataclass(frozen=True)
class Protocol2D:
    """What one peer's 2D evaluation does its own way; everything else in this module is shared.

    A new protocol is one more entry in PROTOCOLS (and `metrics.protocol: <name>` accepts it at once)."""

    name: str
    box_filter: Callable[[np.ndarray], np.ndarray]            # relevancy box filter, float32 [H, W] -> float32
    box_filter_reference: Callable[[np.ndarray], np.ndarray]  # the same, window by window in float64 (tests)
    clean_mask: Callable[[np.ndarray], np.ndarray]            # clean-up of the thresholded mask, -> bool [H, W]
    iou_dtype: type                                           # dtype of the IoU division (V2: torch's float32)


PROTOCOLS: dict[str, Protocol2D] = {p.name: p for p in (
    Protocol2D("langsplat", box_filter_v1, box_filter_v1_reference, mode_filter_v1, np.float64),
    Protocol2D("langsplatv2", box_filter_v2, box_filter_v2_reference, mean_filter_v2, np.float32),
)}
Protocol2DName = choices(PROTOCOLS)  # the `metrics.protocol` setting


def get_protocol(protocol: str | Protocol2D) -> Protocol2D:
    if isinstance(protocol, Protocol2D):
        return protocol
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown 2D protocol {protocol!r}; expected one of {tuple(PROTOCOLS)}")
    return PROTOCOLS[protocol]


def box_filter(r: np.ndarray, protocol: Protocol2DName | Protocol2D = "langsplat") -> np.ndarray:
    """The protocol's relevancy box filter of one map, float32 [H, W] -> float32 [H, W]."""
    return get_protocol(protocol).box_filter(r)


def box_filter_reference(r: np.ndarray, protocol: Protocol2DName | Protocol2D = "langsplat") -> np.ndarray:
    """The protocol's box filter window by window in float64 (slow, obvious; the tests' reference)."""
    return get_protocol(protocol).box_filter_reference(r)


def clean_mask(mask: np.ndarray, protocol: Protocol2DName | Protocol2D = "langsplat") -> np.ndarray:
    return get_protocol(protocol).clean_mask(mask)


def smooth_relevancy(r: np.ndarray, protocol: Protocol2DName | Protocol2D = "langsplat") -> np.ndarray:
    """r <- 0.5*(box(r) + r), float32 (the in-place update of activate_stream / segmentation_process_cuda)."""
    r = _as_f32(r)
    return (np.float32(0.5) * (box_filter(r, protocol) + r)).astype(np.float32)


def normalized_relevancy(s: np.ndarray) -> np.ndarray:
    """clip(2*(s - min)/(max(s - min) + 1e-9) - 1, 0, 1) in float32, op for op as the peers."""
    out = _as_f32(s)
    out = out - out.min()
    out = out / (out.max() + np.float32(1e-9))
    out = out * np.float32(2.0) + np.float32(-1.0)
    return np.clip(out, np.float32(0.0), np.float32(1.0))


# ---------------------------------------------------------------------------------------------- scoring pieces

def mask_iou(pred: np.ndarray, gt: np.ndarray, dtype: type = np.float64) -> float:
    """|pred & gt| / |pred | gt| on boolean masks; 0 when the union is empty (the peers would give NaN).

    dtype float32 reproduces LangSplatV2, whose torch int/int division rounds the IoU to float32.
    """
    p = np.asarray(pred) != 0
    g = np.asarray(gt) != 0
    union = int(np.logical_or(p, g).sum())
    if not union:
        return 0.0
    return float(dtype(np.logical_and(p, g).sum()) / dtype(union))


def predict_mask(r: np.ndarray, protocol: Protocol2DName | Protocol2D = "langsplat",
                 mask_thresh: float = MASK_THRESH) -> tuple[np.ndarray, np.ndarray]:
    """One level's predicted mask (bool [H, W]) and the smoothed map whose max picks the level."""
    s = smooth_relevancy(r, protocol)
    raw = normalized_relevancy(s) > mask_thresh
    return clean_mask(raw, protocol), s


def segment_levels(relevancy_levels: np.ndarray, protocol: Protocol2DName | Protocol2D = "langsplat",
                   mask_thresh: float = MASK_THRESH) -> tuple[int, list[np.ndarray], list[float]]:
    """The protocol's 2D answer to one query: float32 [L, H, W] -> (level kept, bool [H, W] mask per level,
    max(smoothed r) per level). The level kept is the argmax of those maxima (the first on ties, like the peers'
    torch/np argmax), never the best IoU; `ask` answers with the same rule the metrics score."""
    masks, scores = [], []
    for r in relevancy_levels:
        pred, s = predict_mask(r, protocol, mask_thresh)
        masks.append(pred)
        scores.append(float(s.max()))
    return int(np.argmax(np.asarray(scores, dtype=np.float32))), masks, scores


def localization_candidates(filtered: np.ndarray) -> np.ndarray:
    """Every pixel equal to the map's max, as int64 [n, 2] (x, y) (np.nonzero + [::-1]; ties kept)."""
    ys, xs = np.nonzero(filtered == filtered.max())
    return np.stack([xs, ys], axis=1).astype(np.int64)


def candidates_hit(candidates: np.ndarray, boxes: np.ndarray) -> bool:
    """Any candidate (x, y) inside any box, edges inclusive; min/max make corner order irrelevant."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)                        # [k, 4]
    if len(candidates) == 0 or len(b) == 0:
        return False
    x0, x1 = np.minimum(b[:, 0], b[:, 2]), np.maximum(b[:, 0], b[:, 2])           # [k]
    y0, y1 = np.minimum(b[:, 1], b[:, 3]), np.maximum(b[:, 1], b[:, 3])
    cx = candidates[:, 0:1].astype(np.float64)                                    # [n, 1]
    cy = candidates[:, 1:2].astype(np.float64)
    inside = (cx >= x0) & (cx <= x1) & (cy >= y0) & (cy <= y1)                    # [n, k]
    return bool(inside.any())


# ---------------------------------------------------------------------------------------------- per query / frame

@dataclass(frozen=True, eq=False)
class Query2DResult:
    """One (frame, query) pair under one protocol: the numbers that enter the scene means, plus what viz needs."""

    category: str
    iou: float                      # IoU at the chosen level
    level: int                      # segmentation level: argmax of max(smoothed r)
    hit: bool                       # localization hit
    loc_level: int                  # localization level: argmax of max(box(r))
    ious: tuple[float, ...]         # IoU per level
    level_scores: tuple[float, ...]  # max(smoothed r) per level
    loc_scores: tuple[float, ...]   # max(box(r)) per level
    loc_points: np.ndarray          # int64 [n, 2] (x, y) candidates at loc_level
    pred_mask: np.ndarray           # bool [H, W] prediction at the chosen level
    frame: str = ""


def evaluate_query_2d(relevancy_levels: np.ndarray | torch.Tensor, gt: CategoryGT,
                      protocol: Protocol2DName | Protocol2D = "langsplat", mask_thresh: float = MASK_THRESH,
                      matched: bool = True) -> Query2DResult:
    """Score one query: relevancy_levels float32 [L, H, W] (raw LERF relevancy per level) against its GT.

    matched=False: the query's no-match rule fired (pipeline.query.scores), so the answer is an empty mask and no
    localization point: IoU 0 and a miss (the peers' protocol always answers; ours may say "nothing")."""
    proto = get_protocol(protocol)
    rel = _as_f32(relevancy_levels)
    if rel.ndim == 2:
        rel = rel[None]
    if rel.ndim != 3 or rel.shape[0] == 0:
        raise ValueError(f"relevancy_levels must be [L, H, W], got {rel.shape}")
    if rel.shape[1:] != gt.mask.shape:
        raise InputError(f"query {gt.category!r}: relevancy map is {rel.shape[1]}x{rel.shape[2]} (HxW) but the "
                         f"label mask is {gt.mask.shape[0]}x{gt.mask.shape[1]}")
    if not np.isfinite(rel).all():
        raise ValueError(f"query {gt.category!r}: relevancy has non-finite values")
    level, masks, scores = segment_levels(rel, proto, mask_thresh)
    ious = [mask_iou(pred, gt.mask, proto.iou_dtype) for pred in masks]
    filt = [proto.box_filter(r) for r in rel]  # fresh, unmixed maps
    loc_scores = [float(f.max()) for f in filt]
    loc_level = int(np.argmax(np.asarray(loc_scores, dtype=np.float32)))
    loc_pts = localization_candidates(filt[loc_level])
    if not matched:
        empty = np.zeros_like(masks[level])
        return Query2DResult(category=gt.category, iou=0.0, level=level, hit=False, loc_level=loc_level,
                             ious=tuple(0.0 for _ in ious), level_scores=tuple(scores), loc_scores=tuple(loc_scores),
                             loc_points=np.zeros((0, 2), np.int64), pred_mask=empty)
    return Query2DResult(category=gt.category, iou=ious[level], level=level,
                         hit=candidates_hit(loc_pts, gt.boxes), loc_level=loc_level,
                         ious=tuple(ious), level_scores=tuple(scores), loc_scores=tuple(loc_scores),
                         loc_points=loc_pts, pred_mask=masks[level])


def evaluate_frame_2d(relevancy: np.ndarray | torch.Tensor, frame: FrameLabels,
                      protocol: Protocol2DName | Protocol2D = "langsplat",
                      mask_thresh: float = MASK_THRESH) -> list[Query2DResult]:
    """All queries of a frame. relevancy [L, Q, H, W] (get_max_across layout), Q in frame.categories order."""
    rel = _as_f32(relevancy)
    if rel.ndim != 4 or rel.shape[1] != len(frame.categories):
        raise InputError(f"{frame.source or frame.frame_name}: relevancy is {rel.shape}, expected "
                         f"[L, {len(frame.categories)}, {frame.height}, {frame.width}]")
    if rel.shape[2:] != (frame.height, frame.width):
        raise InputError(f"{frame.source or frame.frame_name}: info.width/height: label is "
                         f"{frame.width}x{frame.height} but the relevancy map is {rel.shape[3]}x{rel.shape[2]} (WxH)")
    out = []
    for q, gt in enumerate(frame.categories):
        res = evaluate_query_2d(rel[:, q], gt, protocol, mask_thresh)
        out.append(replace(res, frame=frame.stem))
    return out


# ---------------------------------------------------------------------------------------------- aggregate

@dataclass(frozen=True)
class Lerf2DSummary:
    """Scene numbers: mIoU pooled over all (frame, query) pairs; accuracy = hits / pairs."""

    miou: float
    loc_acc: float
    n_pairs: int
    n_hits: int
    level_counts: tuple[int, ...] = field(default_factory=tuple)  # how often each segmentation level was chosen

    def as_dict(self) -> dict[str, float | int | list[int]]:
        return {"miou": self.miou, "loc_acc": self.loc_acc, "n_pairs": self.n_pairs, "n_hits": self.n_hits,
                "level_counts": list(self.level_counts)}


def summarize(results: Sequence[Query2DResult]) -> Lerf2DSummary:
    """Pool (frame, query) results of one scene (LangSplat's "iou chosen" and "Localization accuracy")."""
    if not results:
        raise InputError("LERF 2D: no (frame, query) pairs to score (is the label/ folder empty?)")
    n = len(results)
    hits = sum(bool(r.hit) for r in results)
    n_levels = max(len(r.ious) for r in results)
    counts = [0] * n_levels
    for r in results:
        counts[r.level] += 1
    return Lerf2DSummary(miou=float(sum(r.iou for r in results) / n), loc_acc=hits / n, n_pairs=n, n_hits=hits,
                         level_counts=tuple(counts))
