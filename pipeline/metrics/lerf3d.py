"""LERF-OVS 3D object selection: mIoU and Acc@0.25 as OpenGaussian's scripts/compute_lerf_iou.py scores them.

Per eval frame and per annotated category: IoU of the rendered selection mask with the GT mask (union 0 -> 0,
missing prediction -> 0, still counted); mIoU = mean over pairs; Acc@t = share of pairs with IoU > t, strictly
(reference/eval3d_protocol.md §1.4). OpenGaussian's prediction is the selected Gaussians' alpha > 0.7.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.core.errors import InputError

ALPHA_THRESH = 0.7   # OpenGaussian: silhouette of the selected Gaussians > 0.7
PNG_THRESH = 10      # both masks are read back as 0..255 images and binarised at > 10


def alpha_to_mask(alpha: np.ndarray, thresh: float = ALPHA_THRESH) -> np.ndarray:
    """Accumulated alpha [H, W] (or [H, W, 1]) -> bool [H, W], strictly greater than `thresh`."""
    a = np.asarray(alpha)
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    return a > thresh


def jpeg_roundtrip(mask: np.ndarray, quality: int = 95, thresh: int = PNG_THRESH) -> np.ndarray:
    """The GT OpenGaussian actually reads: LangSplat's 0/255 JPEG (cv2.imwrite, quality 95) binarised at > 10.

    JPEG ringing moves a few edge pixels; use this only to match OpenGaussian's files bit for bit. The default
    scoring uses the polygon mask itself.
    """
    ok, buf = cv2.imencode(".jpg", (np.asarray(mask) != 0).astype(np.uint8) * 255,
                           [int(cv2.IMWRITE_JPEG_QUALITY), int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE) > thresh


def iou_3d(pred: np.ndarray | None, gt: np.ndarray) -> float:
    """IoU of two binary masks; a missing prediction (None) or an empty union scores 0."""
    g = np.asarray(gt) != 0
    if pred is None:
        return 0.0
    p = np.asarray(pred) != 0
    if p.shape != g.shape:
        raise InputError(f"3D prediction mask is {'x'.join(map(str, p.shape))} but the GT mask is "
                         f"{'x'.join(map(str, g.shape))}")
    union = int(np.logical_or(p, g).sum())
    return float(np.logical_and(p, g).sum()) / union if union else 0.0


@dataclass(frozen=True)
class Query3DResult:
    frame: str
    category: str
    iou: float
    predicted: bool  # False: no mask was produced (counted as IoU 0)


def evaluate_query_3d(pred: np.ndarray | None, gt: np.ndarray, frame: str = "", category: str = "") -> Query3DResult:
    return Query3DResult(frame=frame, category=category, iou=iou_3d(pred, gt), predicted=pred is not None)


@dataclass(frozen=True)
class Lerf3DSummary:
    miou: float
    acc_25: float   # share of pairs with IoU > 0.25 (the paper's LERF "mAcc")
    acc_50: float   # share of pairs with IoU > 0.5
    n_pairs: int
    n_missing: int

    def as_dict(self) -> dict[str, float | int]:
        return {"miou": self.miou, "acc_25": self.acc_25, "acc_50": self.acc_50, "n_pairs": self.n_pairs,
                "n_missing": self.n_missing}


def summarize(results: Sequence[Query3DResult]) -> Lerf3DSummary:
    """Scene means over all (frame, query) pairs."""
    if not results:
        raise InputError("LERF 3D: no (frame, query) pairs to score (is the label/ folder empty?)")
    ious = np.array([r.iou for r in results], dtype=np.float64)
    return Lerf3DSummary(miou=float(ious.mean()), acc_25=float((ious > 0.25).mean()),
                         acc_50=float((ious > 0.5).mean()), n_pairs=len(results),
                         n_missing=sum(not r.predicted for r in results))
