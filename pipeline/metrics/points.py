"""ScanNet-style point metrics, as OpenGaussian's scripts/eval_scannet.py calculate_metrics computes them.

Labels are 0 = ignore, 1..K = target classes (see classes.py for the remap). The prediction is forced to 0 where the
GT is 0, so ignored points never count as false positives. Per class c: IoU_c = |gt=c & pred=c| / |gt=c | pred=c|,
Acc_c = |gt=c & pred=c| / |gt=c|; mIoU and mAcc average over the classes present in the (filtered) GT only;
overall accuracy = correct / labelled points (reference/eval3d_protocol.md §2.5-2.6).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.core.errors import InputError

OPACITY_THRESH = 0.1  # Gaussians with sigmoid(opacity) < 0.1 are ignored


@dataclass(frozen=True, eq=False)
class PointMetrics:
    """One scene. Per-class arrays have K entries for labels 1..K; absent classes have iou 0 and acc NaN."""

    miou: float
    macc: float
    oacc: float
    ious: np.ndarray          # float64 [K]
    accs: np.ndarray          # float64 [K]
    present: np.ndarray       # bool [K]: class occurs in the filtered GT
    gt_counts: np.ndarray     # int64 [K]
    n_valid: int              # labelled points (gt != 0)

    def as_dict(self, names: Sequence[str] | None = None) -> dict[str, object]:
        names = list(names) if names is not None else [str(k + 1) for k in range(len(self.ious))]
        return {"miou": self.miou, "macc": self.macc, "oacc": self.oacc, "n_valid": self.n_valid,
                "per_class": {n: {"iou": float(self.ious[k]), "acc": (float(self.accs[k]) if self.present[k]
                                                                       else None), "n_gt": int(self.gt_counts[k])}
                              for k, n in enumerate(names) if self.present[k]}}


def _labels(x: np.ndarray, what: str) -> np.ndarray:
    a = np.asarray(x)
    if a.ndim != 1:
        raise ValueError(f"{what} labels must be [P], got shape {a.shape}")
    if not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"{what} labels must be integers, got {a.dtype}")
    return a.astype(np.int64)


def point_metrics(pred: np.ndarray, gt: np.ndarray, n_classes: int) -> PointMetrics:
    """pred, gt int [P] with 0 = ignore and 1..n_classes the classes."""
    p = _labels(pred, "pred")
    g = _labels(gt, "gt")
    k = int(n_classes)
    if p.shape != g.shape:
        raise InputError(f"point metrics: {len(p)} predicted labels but {len(g)} GT labels")
    if g.size and (g.min() < 0 or g.max() > k):
        raise ValueError(f"gt labels must lie in 0..{k}, got {g.min()}..{g.max()}")
    p = np.where(g == 0, 0, p)
    p = np.where((p < 0) | (p > k), k + 1, p)                # out-of-range predictions: a bin that matches nothing
    gt_counts = np.bincount(g, minlength=k + 2)[1:k + 1]                              # [K]
    pred_counts = np.bincount(p, minlength=k + 2)[1:k + 1]                            # [K]
    inter = np.bincount(g[g == p], minlength=k + 2)[1:k + 1]                           # [K]
    union = gt_counts + pred_counts - inter
    ious = np.divide(inter, union, out=np.zeros(k, dtype=np.float64), where=union > 0)
    present = gt_counts > 0
    accs = np.divide(inter, gt_counts, out=np.full(k, np.nan), where=present)
    n_valid = int((g != 0).sum())
    correct = int(((g == p) & (g != 0)).sum())
    nan = float("nan")
    return PointMetrics(miou=float(ious[present].mean()) if present.any() else nan,
                        macc=float(accs[present].mean()) if present.any() else nan,
                        oacc=correct / n_valid if n_valid else nan,
                        ious=ious, accs=accs, present=present, gt_counts=gt_counts.astype(np.int64), n_valid=n_valid)


def point_metrics_reference(pred: np.ndarray, gt: np.ndarray, n_classes: int) -> tuple[float, float, float]:
    """OpenGaussian's calculate_metrics loop (numpy instead of torch): (mIoU, mAcc, overall acc)."""
    gt = np.asarray(gt).astype(np.int64)
    pred = np.asarray(pred).astype(np.int64).copy()
    pred[gt == 0] = 0
    total_classes = n_classes + 1
    ious = np.zeros(total_classes)
    correct = np.zeros(total_classes)
    total = np.zeros(total_classes)
    for cls in range(1, total_classes):
        inter = np.sum((gt == cls) & (pred == cls))
        union = np.sum((gt == cls) | (pred == cls))
        ious[cls] = inter / union if union else 0.0
        correct[cls] = inter
        total[cls] = np.sum(gt == cls)
    classes = np.unique(gt)
    classes = classes[classes != 0]
    valid = gt != 0
    acc = np.sum((gt == pred) & valid) / np.sum(valid) if valid.any() else float("nan")
    with np.errstate(invalid="ignore", divide="ignore"):
        class_acc = correct / total
    return float(ious[classes].mean()), float(class_acc[classes].mean()), float(acc)


def low_opacity(opacity: np.ndarray, is_logit: bool = True, thresh: float = OPACITY_THRESH) -> np.ndarray:
    """bool [P]: sigmoid(opacity) < thresh (pass is_logit=False for opacities already in [0, 1])."""
    o = np.asarray(opacity)
    if is_logit:
        with np.errstate(over="ignore"):
            o = 1.0 / (1.0 + np.exp(-o))
    return o < thresh


def ignore_points(gt: np.ndarray, ignore: np.ndarray) -> np.ndarray:
    """GT copy with ignored points set to 0 (e.g. ignore = low_opacity(...))."""
    g = np.asarray(gt).astype(np.int64).copy()
    ign = np.asarray(ignore, dtype=bool)
    if ign.shape != g.shape:
        raise InputError(f"point metrics: ignore mask has {ign.size} entries but there are {g.size} points")
    g[ign] = 0
    return g


def predict_by_cosine(point_feats: np.ndarray, text_feats: np.ndarray) -> np.ndarray:
    """OpenGaussian's rule: label = argmax_c cos(text_c, feat) + 1 over the K classes only; zero features -> 1."""
    f = np.asarray(point_feats, dtype=np.float32)                                 # [P, D]
    t = np.asarray(text_feats, dtype=np.float32)                                  # [K, D]
    f = f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-12)
    t = t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    return (f @ t.T).argmax(axis=1).astype(np.int64) + 1                          # [P]


def average(metrics: Sequence[PointMetrics]) -> tuple[float, float]:
    """(mean mIoU, mean mAcc) over scenes, the figure papers report."""
    if not metrics:
        raise InputError("point metrics: no scenes to average")
    return float(np.mean([m.miou for m in metrics])), float(np.mean([m.macc for m in metrics]))
