"""The ceiling: the same query protocol fed perfect features, for scenes that carry their ground truth (oracle/).

Why: a metric alone cannot tell a bug from a limit of the protocol (a 30x30 box filter on a small image, a
rendered alpha > 0.7 of a fuzzy reconstruction). The ceiling is what the protocol gives when the language part is
perfect and everything else (the trained Gaussians, the renders, the thresholds, the scoring) is the same.

2D: every pixel of an eval frame gets the oracle image feature of the object its oracle id map names (id 0, no
    object, gets the oracle's "nothing" feature); the relevancy maps of those features are scored as usual.
3D: every Gaussian gets the object it draws the most blending weight on over the training views. The votes
    V[i, k] = sum over views and pixels p of w_i(p) [id(p) = k] are the gradient of sum_p <render(p), onehot(id(p))>
    with respect to per-Gaussian colours (render = sum_i w_i c_i is linear in the colours), so one backward pass
    per view gives them exactly, for either rasterizer. A query then selects the Gaussians of the objects its
    category names, and they are rendered to a mask as the trained selection is.
`blend_votes` is also how the trained path learns which Gaussians semantic supervision ever reached.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import Tensor

from pipeline.query.relevancy import relevancy
from pipeline.render.weights import blend_votes


def labels_from_votes(votes: Tensor, min_weight: float = 1e-3) -> Tensor:
    """argmax class per Gaussian, -1 where its total weight is below min_weight (never drawn) -> int64 [N]."""
    lab = votes.argmax(dim=1)
    return torch.where(votes.sum(1) >= min_weight, lab, torch.full_like(lab, -1))


def category_ids(objects: Mapping[int, str], category: str) -> list[int]:
    """The oracle object ids a label category names (exact name, case-insensitive; several objects may share it)."""
    c = category.strip().lower()
    return sorted(i for i, name in objects.items() if name.strip().lower() == c)


def perfect_relevancy(id_map: np.ndarray, objects: Mapping[int, str], text, pos: Tensor, neg: Tensor,
                      temperature: float, formula: str = "lerf") -> Tensor:
    """2D relevancy [Q, H, W] float32 of the oracle image features of an id map (uint16 [H, W], 0 = no object)."""
    ids = np.asarray(id_map).astype(np.int64)
    uniq, inv = np.unique(ids, return_inverse=True)  # [U], [H*W]
    names = [objects.get(int(i)) if i != 0 else None for i in uniq.tolist()]
    feats = torch.as_tensor(text.encode_image_names(names), device=pos.device)  # [U, D]
    rel = relevancy(feats, pos.float(), neg.float(), temperature, formula=formula)  # [U, Q]
    inv_t = torch.as_tensor(inv.reshape(-1), device=pos.device)
    return rel[inv_t].T.reshape(pos.shape[0], *ids.shape).contiguous()  # [Q, H, W]


def oracle_labels(gaussians: Mapping[str, Tensor], Ks: Tensor, w2c: Tensor, id_maps: Sequence[np.ndarray],
                  width: int, height: int, min_weight: float = 1e-3) -> Tensor:
    """Each Gaussian's oracle object id (0 = it draws on no object, -1 = never drawn) from the id maps of the
    given views (uint16 [H, W], 0 = none), weighted by the appearance opacity the 3D masks are rendered with."""
    dev = gaussians["means"].device
    uniq = np.unique(np.concatenate([np.unique(m) for m in id_maps])) if id_maps else np.zeros(1, np.int64)
    uniq = np.union1d(uniq, [0]).astype(np.int64)  # class k <-> object id uniq[k]; class 0 <-> id 0
    lut = {int(i): k for k, i in enumerate(uniq.tolist())}
    maps = [torch.as_tensor(np.vectorize(lut.__getitem__, otypes=[np.int64])(m) if m.size else m.astype(np.int64))
            for m in id_maps]
    votes = blend_votes(gaussians, torch.sigmoid(gaussians["opacities"]), Ks, w2c, maps, len(uniq), width, height)
    cls = labels_from_votes(votes, min_weight)  # [N] class or -1
    ids = torch.as_tensor(uniq, device=dev)[cls.clamp_min(0)]
    return torch.where(cls >= 0, ids, torch.full_like(ids, -1))
