"""Text queries against a trained scene: 2D relevancy maps, 3D Gaussian selection, point classes.

Fast path (default for codebook attention): relevancy only needs dot products of the *unit* language feature with
the texts, and with L_hat = A V those are A (V t) / sqrt(A G A^T) (see models/attention.FoldedAttention), so a
query costs one [d, Nc] matmul + softmax + [Nc, T] and [Nc, Nc] matmuls per pixel/Gaussian and never builds the
512-D features. The direct path (fast=False; and always for the MLP decoder) decodes the 512-D unit features and
calls pipeline.query.relevancy.relevancy on them; the tests check the two agree.

3D (paper §3.3: attention commutes with rasterization): a Gaussian's language feature is the attention applied to
its own LD feature m_i, so querying Gaussians is the same computation over [N, d] instead of [H, W, d].
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from pipeline.core.errors import ParamError
from pipeline.models.attention import CodebookAttention, Decoder, FoldedAttention
from pipeline.query.relevancy import relevancy

CHUNK = 1 << 20  # rows per step: bounds the [rows, Nc] / [rows, D] temporaries


def _cat(parts: list[Tensor]) -> Tensor:
    return parts[0] if len(parts) == 1 else torch.cat(parts)  # one chunk: no copy of a full-size map


# ------------------------------------------------------------------------------------------ features
@torch.no_grad()
def language_features(ld: Tensor, module: Decoder, fast: bool = True, chunk: int = CHUNK) -> Tensor:
    """Unit language features [..., D] of LD features ld [..., d] (pixels or Gaussians).

    fast: FoldedAttention (fp16 on CUDA); returns that dtype. Otherwise the module's own fp32 forward.
    """
    flat = ld.reshape(-1, ld.shape[-1])                                            # [P, d]
    if fast and isinstance(module, CodebookAttention):
        fa = FoldedAttention(module)
        parts = [fa.features(flat[a:a + chunk]) for a in range(0, flat.shape[0], chunk)]
    else:
        parts = [F.normalize(module(flat[a:a + chunk].float())[0], dim=-1) for a in range(0, flat.shape[0], chunk)]
    return _cat(parts).reshape(*ld.shape[:-1], -1)                                  # [..., D]


@torch.no_grad()
def text_scores(ld: Tensor, module: Decoder, text: Tensor, fast: bool = True, chunk: int = CHUNK) -> Tensor:
    """cos(unit language feature, text) for unit text [T, D]: ld [..., d] -> [..., T] float32."""
    flat = ld.reshape(-1, ld.shape[-1])                                            # [P, d]
    if fast and isinstance(module, CodebookAttention):
        fa = FoldedAttention(module)
        table = fa.text_table(text)                                                 # [Nc, T]
        parts = [fa.scores(flat[a:a + chunk], table).float() for a in range(0, flat.shape[0], chunk)]
    else:
        t = text.to(flat.device, torch.float32)
        parts = [language_features(flat[a:a + chunk], module, fast=False) @ t.T
                 for a in range(0, flat.shape[0], chunk)]
    return _cat(parts).reshape(*ld.shape[:-1], text.shape[0])                       # [..., T]


def relevancy_from_scores(s_pos: Tensor, s_neg: Tensor, temperature: float = 10.0,
                          formula: str = "lerf") -> Tensor:
    """LERF relevancy from precomputed text scores s_pos [..., Q], s_neg [..., J] -> [..., Q].

    Feeds the scores to pipeline.query.relevancy.relevancy as 'features' against one-hot 'texts' (a dot product with a
    one-hot vector is exact), so the one shared formula is used and not copied here.
    """
    q, j = s_pos.shape[-1], s_neg.shape[-1]
    s = torch.cat([s_pos, s_neg], dim=-1).float()                                   # [..., Q+J]
    eye = torch.eye(q + j, device=s.device)                                         # [Q+J, Q+J]
    return relevancy(s, eye[:q], eye[q:], temperature, formula=formula)


def _relevancy(x: Tensor, module: Decoder, pos: Tensor, neg: Tensor, temperature: float, fast: bool,
               formula: str) -> Tensor:
    """x [..., d] -> [..., Q] float32."""
    if fast and isinstance(module, CodebookAttention):
        s = text_scores(x, module, torch.cat([pos, neg]), fast=True)               # [..., Q+J]
        return relevancy_from_scores(s[..., :pos.shape[0]], s[..., pos.shape[0]:], temperature, formula)
    dev = x.device
    return relevancy(language_features(x, module, fast=False), pos.to(dev).float(), neg.to(dev).float(),
                     temperature, formula=formula)


def relevancy_maps(ld_levels: Tensor, modules: list[Decoder], pos_text: Tensor, neg_text: Tensor,
                   temperature: float = 10.0, fast: bool = True, formula: str = "lerf") -> Tensor:
    """2D: rendered LD maps ld_levels [L, H, W, d], one decoder per level -> relevancy [L, Q, H, W] float32.
    formula: a name in pipeline.query.relevancy.RELEVANCY."""
    if ld_levels.shape[0] != len(modules):
        raise ValueError(f"{ld_levels.shape[0]} LD levels but {len(modules)} decoders")
    return torch.stack([_relevancy(ld_levels[i], mod, pos_text, neg_text, temperature, fast, formula)
                        .permute(2, 0, 1) for i, mod in enumerate(modules)])       # [L, Q, H, W]


def gaussian_relevancy(m_levels: Tensor, modules: list[Decoder], pos_text: Tensor, neg_text: Tensor,
                       temperature: float = 10.0, fast: bool = True, formula: str = "lerf") -> Tensor:
    """3D: per-Gaussian LD features m_levels [L, N, d] -> per-Gaussian relevancy [L, N, Q] float32."""
    if m_levels.shape[0] != len(modules):
        raise ValueError(f"{m_levels.shape[0]} LD levels but {len(modules)} decoders")
    return torch.stack([_relevancy(m_levels[i], mod, pos_text, neg_text, temperature, fast, formula)
                        for i, mod in enumerate(modules)])                          # [L, N, Q]


@torch.no_grad()
def classify_gaussians(m: Tensor, module: Decoder, class_text: Tensor, fast: bool = True) -> Tensor:
    """Point benchmark: class of each Gaussian = argmax cosine of its language feature with the class texts.

    m [N, d], class_text [K, D] unit -> int64 [N] in [0, K) (no negatives, no background; OpenGaussian §2.5).
    """
    return text_scores(m, module, class_text, fast=fast).argmax(dim=-1)


# ------------------------------------------------------------------------------------------ 3D selection
@dataclass(frozen=True)
class Selection3DConfig:
    """Which Gaussians answer a text query, and when the answer is "nothing".

    Candidates: Gaussians semantic supervision reached (support > min_support: their summed semantic blending
    weight on masked training pixels, stage 1's `sem_support`) and, if set, opacity > min_opacity.
    Level: per query, the level whose candidates reach the largest relevancy (or the fixed `level`).
    No match: the query matches iff its best candidate's relevancy exceeds `no_match` (0.5: some Gaussian prefers
    the text over every canonical negative); otherwise nothing is selected, in 3D and in 2D.
    Rule: "gap" selects the candidates within `gap` of the best candidate's relevancy; "minmax" is VALA's
    clip(2u - 1, 0, 1) > tau on the min-max normalised relevancy u. Both also need relevancy > no_match.
    Smoothing (smooth_k > 0, VALA's): every rule reads r~_i = (r_i + mean of r over i's smooth_k nearest
    Gaussians, i included) / 2, so one Gaussian's noisy feature neither drops out of its object nor sets the
    best value alone; smooth_k = 0 reads the raw relevancy.
    """

    rule: str = "gap"
    gap: float = 0.15
    smooth_k: int = 10
    tau: float = 0.6                      # rule "minmax" (VALA scripts/eval_lerf_ovs_3d.sh)
    no_match: float = 0.5
    min_support: float | None = 0.01      # None: every Gaussian is a candidate
    min_opacity: float | None = None
    level: int | None = None

    def validate(self) -> None:
        if self.rule not in ("gap", "minmax"):
            raise ParamError(f"rule: must be 'gap' or 'minmax', got {self.rule!r}")
        if not 0.0 < self.gap < 1.0:
            raise ParamError(f"gap: must be in (0, 1), got {self.gap}")
        if not isinstance(self.smooth_k, int) or isinstance(self.smooth_k, bool) or self.smooth_k < 0:
            raise ParamError(f"smooth_k: must be an integer >= 0, got {self.smooth_k!r}")
        if not 0.0 <= self.tau < 1.0:
            raise ParamError(f"tau: must be in [0, 1), got {self.tau}")
        if not 0.0 <= self.no_match < 1.0:
            raise ParamError(f"no_match: must be in [0, 1), got {self.no_match}")
        if self.min_support is not None and not self.min_support >= 0.0:
            raise ParamError(f"min_support: must be >= 0 or null, got {self.min_support}")
        if self.min_opacity is not None and not 0.0 <= self.min_opacity < 1.0:
            raise ParamError(f"min_opacity: must be in [0, 1) or null, got {self.min_opacity}")
        if self.level is not None and self.level < 0:
            raise ParamError(f"level: must be >= 0 or null, got {self.level}")


@dataclass(frozen=True)
class Selection3D:
    selected: Tensor        # bool [Q, N]
    level: Tensor           # int64 [Q] level used per query
    max_relevancy: Tensor   # float32 [Q] largest candidate relevancy on that level (-inf: no candidate)
    matched: Tensor         # bool [Q] max_relevancy > no_match


def candidates(n: int, cfg: Selection3DConfig, opacities: Tensor | None = None, support: Tensor | None = None,
               device=None) -> Tensor:
    """bool [N]: the Gaussians a query may select (see Selection3DConfig)."""
    cand = torch.ones(n, dtype=torch.bool, device=device)
    if cfg.min_support is not None:
        if support is None:
            raise ValueError("Selection3DConfig.min_support is set but no semantic support was given")
        cand &= support.reshape(n).to(cand.device) > cfg.min_support
    if cfg.min_opacity is not None:
        if opacities is None:
            raise ValueError("Selection3DConfig.min_opacity is set but no opacities were given")
        cand &= opacities.reshape(n).to(cand.device) > cfg.min_opacity
    return cand


def knn_indices(means: Tensor, k: int) -> Tensor:
    """int64 [N, k]: each Gaussian's k nearest Gaussians by centre (itself first), via scipy's cKDTree on CPU."""
    from scipy.spatial import cKDTree

    x = means.detach().float().cpu().numpy()
    k = max(1, min(int(k), len(x)))
    _, idx = cKDTree(x).query(x, k=k, workers=-1)
    return torch.as_tensor(idx.reshape(len(x), k), dtype=torch.int64, device=means.device)


def smooth_knn(rel: Tensor, neighbors: Tensor) -> Tensor:
    """0.5 (r + mean of r over each Gaussian's neighbours): rel [L, N, Q], neighbors int64 [N, k] -> [L, N, Q].

    As a sparse [N, N] averaging matrix times [N, L*Q], so memory stays O(N k + N L Q) at any N (a gather of
    [L, N, k, Q] would be gigabytes at 1M Gaussians and 60 queries)."""
    L, N, Q = rel.shape
    k = neighbors.shape[1]
    rows = torch.arange(N, device=rel.device).repeat_interleave(k)                   # [N k]
    avg = torch.sparse_coo_tensor(torch.stack([rows, neighbors.reshape(-1).to(rel.device)]),
                                  torch.full((N * k,), 1.0 / k, device=rel.device), (N, N),
                                  check_invariants=False)  # indices are in range by construction
    x = rel.permute(1, 0, 2).reshape(N, L * Q).float()                              # [N, L*Q]
    mean = torch.sparse.mm(avg, x).reshape(N, L, Q).permute(1, 0, 2)                 # [L, N, Q]
    return 0.5 * (rel.float() + mean)


@torch.no_grad()
def select_gaussians(rel: Tensor, cfg: Selection3DConfig, opacities: Tensor | None = None,
                     support: Tensor | None = None, neighbors: Tensor | None = None) -> Selection3D:
    """rel [L, N, Q] (gaussian_relevancy), opacities [N] in [0, 1], support [N], neighbors [N, k] (knn_indices,
    needed iff cfg.smooth_k > 0) -> Selection3D."""
    cfg.validate()
    L, N, Q = rel.shape
    if cfg.smooth_k > 0:
        if neighbors is None:
            raise ValueError("Selection3DConfig.smooth_k > 0 but no neighbour indices were given (knn_indices)")
        rel = smooth_knn(rel, neighbors[:, :cfg.smooth_k])
    cand = candidates(N, cfg, opacities, support, rel.device)                      # [N]
    neg_inf = torch.tensor(float("-inf"), device=rel.device)
    r_c = torch.where(cand[None, :, None], rel, neg_inf)                           # [L, N, Q]
    mx_lq = r_c.amax(dim=1)                                                         # [L, Q]
    if cfg.level is not None:
        if cfg.level >= L:
            raise ValueError(f"Selection3DConfig.level {cfg.level} but only {L} levels")
        level = torch.full((Q,), cfg.level, dtype=torch.int64, device=rel.device)
    else:
        level = mx_lq.argmax(dim=0)                                                 # [Q] first max on ties
    r = rel.permute(2, 0, 1)[torch.arange(Q, device=rel.device), level]            # [Q, N]
    mx = torch.where(cand[None], r, neg_inf).amax(dim=1, keepdim=True)             # [Q, 1]
    if cfg.rule == "gap":
        sel = r >= mx - cfg.gap
    else:
        mn = torch.where(cand[None], r, -neg_inf).amin(dim=1, keepdim=True)        # [Q, 1]
        u = (r - mn) / (mx + 1e-9 - mn)                                             # [Q, N]
        sel = (2.0 * u - 1.0).clamp(0.0, 1.0) > cfg.tau
    matched = mx.squeeze(1) > cfg.no_match                                          # [Q]
    sel = sel & cand[None] & (r > cfg.no_match) & matched[:, None]
    return Selection3D(sel, level, mx.squeeze(1).float(), matched)


# ------------------------------------------------------------------------------------------ rendering
@torch.no_grad()
def render_selection_mask(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, selected: Tensor,
                          viewmat: Tensor, K: Tensor, width: int, height: int, alpha_thresh: float = 0.7,
                          backend: str = "auto") -> Tensor:
    """Accumulated alpha of ONLY the selected Gaussians (their own opacity) > alpha_thresh -> bool [H, W].

    OpenGaussian uses 0.7; VALA's PNG > 10 test is ~0.041. Nothing selected -> all False (no render).
    """
    from pipeline.render import rasterize

    idx = selected.reshape(-1).nonzero().squeeze(1)                                 # [n]
    if idx.numel() == 0:
        return torch.zeros(height, width, dtype=torch.bool, device=means.device)
    colors = torch.ones(idx.numel(), 1, dtype=means.dtype, device=means.device)     # [n, 1] (unused)
    _, alpha, _ = rasterize(means[idx], quats[idx], scales[idx], opacities[idx], colors, viewmat[None], K[None],
                            width, height, backend=backend)                         # alpha [1, H, W, 1]
    return alpha[0, :, :, 0] > alpha_thresh


@torch.no_grad()
def commutation_check(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, m: Tensor,
                      module: CodebookAttention, viewmat: Tensor, K: Tensor, width: int, height: int,
                      channel_chunk: int = 64, min_alpha: float = 0.5, backend: str = "auto") -> float:
    """Mean cosine, over pixels with accumulated alpha > min_alpha, between
    (a) attention applied to the rendered LD map  Attn(sum_i w_i m_i), and
    (b) the rendering of per-Gaussian attended features  sum_i w_i Attn(m_i)  (D channels, channel_chunk at a time).
    1 when attention is linear on the blended m or one Gaussian dominates each pixel. opacities: the ones the LD
    features are rendered with (stage 1's semantic opacity). Returns nan when no pixel passes min_alpha.
    """
    from pipeline.render import rasterize

    vm, Ks = viewmat[None], K[None]
    ld, alpha, _ = rasterize(means, quats, scales, opacities, m, vm, Ks, width, height, backend=backend)
    l2d, _ = module(ld[0])                                                          # [H, W, D]
    lg, _ = module(m)                                                               # [N, D]
    parts = [rasterize(means, quats, scales, opacities, lg[:, c:c + channel_chunk].contiguous(), vm, Ks, width,
                       height, backend=backend)[0][0] for c in range(0, lg.shape[1], channel_chunk)]
    l3d = torch.cat(parts, dim=-1)                                                  # [H, W, D]
    keep = alpha[0, :, :, 0] > min_alpha                                            # [H, W]
    if not bool(keep.any()):
        return float("nan")
    return float(F.cosine_similarity(l2d[keep], l3d[keep], dim=-1).mean())
