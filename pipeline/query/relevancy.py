"""LERF relevancy: how much a feature prefers a text query over the canonical negatives.

rel_q = min_j exp(t*s_q) / (exp(t*s_q) + exp(t*s_j)),   s = feats . text   (LangSplat/LERF, see
reference/langsplat_protocol.md §2). The fast path uses exp(a)/(exp(a)+exp(b)) = sigmoid(a-b) and, since sigmoid is
increasing, min_j sigmoid(t*(s_q - s_j)) = sigmoid(t*(s_q - max_j s_j)): O(Q+J) per feature instead of O(Q*J), and no
exp() that can overflow for non-unit features. `relevancy_reference` is the formula written out, for the tests.

Every caller (2D maps and 3D selection, fast and direct paths, the ceiling) goes through `relevancy(...,
formula=)`, which looks the formula up in RELEVANCY: another formula is one more entry there.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from pipeline.core.params import choices

NEGATIVES: tuple[str, ...] = ("object", "things", "stuff", "texture")


def _check(feats: Tensor, pos: Tensor, neg: Tensor) -> None:
    if pos.ndim != 2 or neg.ndim != 2:
        raise ValueError(f"pos and neg must be [Q, D] and [J, D], got {tuple(pos.shape)} and {tuple(neg.shape)}")
    d = feats.shape[-1]
    if pos.shape[1] != d or neg.shape[1] != d:
        raise ValueError(f"feature dim {d} != text dims {pos.shape[1]} (pos), {neg.shape[1]} (neg)")
    if neg.shape[0] == 0:
        raise ValueError("relevancy needs at least one negative (min over an empty set)")


def _compute_dtype(feats: Tensor) -> torch.dtype:
    # fp16/bf16 features are scored in fp32: the sigmoid argument t*(s_q - s_j) needs the precision.
    return feats.dtype if feats.dtype == torch.float64 else torch.float32


def lerf_relevancy(feats: Tensor, pos: Tensor, neg: Tensor, temperature: float = 10.0,
                   chunk_size: int = 1 << 18) -> Tensor:
    """LERF's formula (module docstring), rows `chunk_size` at a time so a full-resolution [H, W, 512] map never
    materialises a [H*W, Q, J] tensor. feats [..., D], pos [Q, D], neg [J, D] (checked) -> [..., Q]."""
    dt = _compute_dtype(feats)
    lead = feats.shape[:-1]
    flat = feats.reshape(-1, feats.shape[-1])                                     # [N, D]
    p = pos.to(device=feats.device, dtype=dt)                                     # [Q, D]
    n = neg.to(device=feats.device, dtype=dt)                                     # [J, D]
    out = torch.empty((flat.shape[0], p.shape[0]), dtype=dt, device=feats.device)  # [N, Q]
    step = max(1, int(chunk_size))
    for a in range(0, flat.shape[0], step):
        f = flat[a:a + step].to(dt)                                               # [n, D]
        s_pos = f @ p.T                                                           # [n, Q]
        s_neg_max = (f @ n.T).amax(dim=-1, keepdim=True)                          # [n, 1] hardest negative
        out[a:a + step] = torch.sigmoid(temperature * (s_pos - s_neg_max))
    return out.reshape(*lead, p.shape[0])                                         # [..., Q]


# name -> (feats [..., D], pos [Q, D], neg [J, D], temperature, chunk_size) -> [..., Q]; a formula may read the
# features only through their dot products with the texts (the fast path hands it those scores, see
# pipeline.query.scores.relevancy_from_scores)
RELEVANCY: dict[str, Callable[[Tensor, Tensor, Tensor, float, int], Tensor]] = {"lerf": lerf_relevancy}
RelevancyName = choices(RELEVANCY)


def relevancy(feats: Tensor, pos: Tensor, neg: Tensor, temperature: float = 10.0,
              chunk_size: int = 1 << 18, *, formula: RelevancyName = "lerf") -> Tensor:
    """Relevancy of every feature row for every positive text. feats [..., D], pos [Q, D], neg [J, D] -> [..., Q].

    Features are used as given (the caller normalises when its protocol says so)."""
    if formula not in RELEVANCY:
        raise ValueError(f"unknown relevancy formula {formula!r}; expected one of {tuple(RELEVANCY)}")
    _check(feats, pos, neg)
    return RELEVANCY[formula](feats, pos, neg, temperature, chunk_size)


def relevancy_reference(feats: Tensor, pos: Tensor, neg: Tensor, temperature: float = 10.0) -> Tensor:
    """The formula as written, pair by pair, in float64 (slow; overflows for |t*s| > ~700). For tests only."""
    _check(feats, pos, neg)
    f = feats.reshape(-1, feats.shape[-1]).double()                               # [N, D]
    s_pos = f @ pos.double().T                                                    # [N, Q]
    s_neg = f @ neg.double().T                                                    # [N, J]
    out = torch.empty_like(s_pos)
    for q in range(s_pos.shape[1]):
        e_p = torch.exp(temperature * s_pos[:, q])                                # [N]
        best = None
        for j in range(s_neg.shape[1]):
            e_n = torch.exp(temperature * s_neg[:, j])                            # [N]
            pj = e_p / (e_p + e_n)
            best = pj if best is None else torch.minimum(best, pj)
        out[:, q] = best
    return out.reshape(*feats.shape[:-1], pos.shape[0])
