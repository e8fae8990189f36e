"""LangSplat's extra mask NMS (`preprocess.py: mask_nms`), vectorised, plus the literal loop as a reference.

LangSplat's rule, per level, on masks sorted by score = stability * predicted_iou (descending):
  - drop j if its max IoU with any higher-ranked mask is > iou_thr (not greedy: a suppressor may itself be dropped);
  - drop masks with score <= score_thr;
  - drop a mask c if, for some other mask r (any rank), c is >= 85% covered by r while the overlap is < 50% of r,
    and 1 - (inter/|c|)(inter/|r|) > 1 - inner_thr. (The original splits this into triu/tril(diagonal=1) parts
    that overlap on the first superdiagonal; AND-ing both is the same as one max over all r, which we use.)
  - kept masks stay in their original order.
Fixes of LangSplat's faults (same in both implementations): empty masks (area 0, whose IoU is 0/0 there) are
dropped first; ties in score are broken by the original index (stable sort); when nothing passes, the result is
empty (LangSplat's top-3 fallback raised IndexError).

All pairwise intersections come from one Gram matrix of the flattened masks (exact: 0/1 values and integer sums
below 2**24 per chunk are exact in fp16/fp32 products with fp32 accumulation).
"""

from __future__ import annotations

import numpy as np
import torch

NESTED_COVER = 0.85  # "c is (almost) inside r": inter/|c| >= 0.85 (hard-coded in LangSplat)
NESTED_SHARE = 0.5  # ... while the overlap is a small part of r: inter/|r| < 0.5
_EXACT_SUM = 1 << 24  # largest pixel chunk whose fp32 integer sums are exact


def _mm_exact(a: torch.Tensor) -> torch.Tensor:
    """[N,C] 0/1 chunk -> [N,N] int64 Gram; half inputs with fp32 output on CUDA, fp32 elsewhere."""
    if a.device.type == "cuda":
        h = a.to(torch.float16)
        try:
            return torch.mm(h, h.T, out_dtype=torch.float32).to(torch.int64)
        except (RuntimeError, TypeError):  # older torch without mm(out_dtype=)
            pass
    f = a.to(torch.float32)
    return torch.mm(f, f.T).to(torch.int64)


def mask_intersections(flat: torch.Tensor, max_chunk_bytes: int = 1 << 30) -> torch.Tensor:
    """Exact |Mi ∩ Mj| for bool masks flat [N,P] -> int64 [N,N] (diagonal = areas), chunked over pixels."""
    n, p = flat.shape
    out = torch.zeros((n, n), dtype=torch.int64, device=flat.device)
    if n == 0 or p == 0:
        return out
    chunk = int(max(1, min(p, _EXACT_SUM, max_chunk_bytes // (4 * n))))
    for c0 in range(0, p, chunk):
        out += _mm_exact(flat[:, c0:c0 + chunk])  # [N, N]
    return out


def langsplat_mask_nms(masks: np.ndarray | torch.Tensor, scores: np.ndarray | torch.Tensor, iou_thr: float = 0.8,
                       score_thr: float = 0.7, inner_thr: float = 0.5,
                       device: str | torch.device | None = None) -> np.ndarray:
    """Indices (ascending, int64) of the masks [N,H,W] that LangSplat's mask_nms keeps. Vectorised."""
    m = torch.as_tensor(masks)
    dev = torch.device(device) if device is not None else m.device
    m = m.to(dev)
    s = torch.as_tensor(scores).to(dev)
    n = int(m.shape[0])
    if n == 0:
        return np.zeros((0,), np.int64)
    inter_all = mask_intersections(m.reshape(n, -1).bool())  # [N, N] int64
    valid = torch.nonzero(inter_all.diagonal() > 0).squeeze(1)  # [V] non-empty masks
    if valid.numel() == 0:
        return np.zeros((0,), np.int64)
    s_sorted, order = torch.sort(s[valid], descending=True, stable=True)  # [V]
    idx = valid[order]  # [V] original index of each rank
    inter_i = inter_all[idx][:, idx]  # [V, V] int64, ranked
    area_i = inter_i.diagonal()  # [V]
    union = (area_i[:, None] + area_i[None, :] - inter_i).to(torch.float32)  # [V, V]
    inter = inter_i.to(torch.float32)
    area = area_i.to(torch.float32)
    iou = inter / union  # [V, V]
    iou_max = torch.triu(iou, diagonal=1).max(dim=0).values  # [V] max IoU with higher-ranked masks
    share_row = inter / area[:, None]  # [V, V] part of row mask r in the overlap
    share_col = inter / area[None, :]  # [V, V] part of column mask c in the overlap
    nested = (share_col >= NESTED_COVER) & (share_row < NESTED_SHARE)  # c nested in r
    inner = torch.where(nested, 1 - share_col * share_row, torch.zeros_like(inter))  # [V, V]
    inner_max = inner.max(dim=0).values  # [V]
    keep = (iou_max <= iou_thr) & (s_sorted > score_thr) & (inner_max <= 1 - inner_thr)
    return torch.sort(idx[keep]).values.cpu().numpy().astype(np.int64)


def langsplat_mask_nms_reference(masks: np.ndarray | torch.Tensor, scores: np.ndarray | torch.Tensor,
                                 iou_thr: float = 0.8, score_thr: float = 0.7, inner_thr: float = 0.5) -> np.ndarray:
    """LangSplat's double loop, transcribed (with the fixes listed in the module docstring). Slow; for tests."""
    m = torch.as_tensor(masks).bool().cpu()
    s = torch.as_tensor(scores).cpu()
    areas_all = m.flatten(1).sum(1)
    valid = torch.nonzero(areas_all > 0).squeeze(1)
    if valid.numel() == 0:
        return np.zeros((0,), np.int64)
    scores_v, order = s[valid].sort(dim=0, descending=True, stable=True)
    idx = valid[order]
    num = idx.shape[0]
    masks_ord = m[idx]
    masks_area = torch.sum(masks_ord, dim=(1, 2), dtype=torch.float)
    iou_matrix = torch.zeros((num, num), dtype=torch.float)
    inner_iou_matrix = torch.zeros((num, num), dtype=torch.float)
    for i in range(num):
        for j in range(i, num):
            intersection = torch.sum(torch.logical_and(masks_ord[i], masks_ord[j]), dtype=torch.float)
            union = torch.sum(torch.logical_or(masks_ord[i], masks_ord[j]), dtype=torch.float)
            iou_matrix[i, j] = intersection / union
            if intersection / masks_area[i] < 0.5 and intersection / masks_area[j] >= 0.85:
                inner_iou_matrix[i, j] = 1 - (intersection / masks_area[j]) * (intersection / masks_area[i])
            if intersection / masks_area[i] >= 0.85 and intersection / masks_area[j] < 0.5:
                inner_iou_matrix[j, i] = 1 - (intersection / masks_area[j]) * (intersection / masks_area[i])
    iou_matrix.triu_(diagonal=1)
    iou_max, _ = iou_matrix.max(dim=0)
    inner_max_u, _ = torch.triu(inner_iou_matrix, diagonal=1).max(dim=0)
    inner_max_l, _ = torch.tril(inner_iou_matrix, diagonal=1).max(dim=0)
    keep = iou_max <= iou_thr
    keep &= scores_v > score_thr
    keep &= inner_max_u <= 1 - inner_thr
    keep &= inner_max_l <= 1 - inner_thr
    return np.sort(idx[keep].numpy()).astype(np.int64)
