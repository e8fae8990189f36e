"""Structured language codebook (paper appendix): cosine k-means for every k in [k_min, k_max], N_c by silhouette.

k-means "with cosine similarity" is spherical k-means, implemented here in torch: rows are L2-normalised, each
row goes to the centroid of highest cosine, a centroid is the normalised mean of its rows; k-means++ seeding
(squared chordal distance 2 - 2cos, i.e. Euclidean k-means++ on the unit sphere) from a numpy Generator seeded by
(seed, k, init); n_init restarts, the one with the highest total cosine wins; an empty cluster is re-seeded with
the row farthest from its centroid. Deterministic: cluster sums are a one-hot matmul (no atomics).
N_c = argmax of sklearn's silhouette score with the cosine metric on one seeded subsample of at most
`silhouette_sample` rows (the same rows for every k; the cosine distances of that sample are computed once with
sklearn's cosine_distances and passed as metric="precomputed", which is what metric="cosine" computes).
The codebook S_j is the plain mean of the cluster's rows as given (the paper's equation); its L2-normalised copy
is also returned.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from sklearn.metrics import silhouette_score
from sklearn.metrics.pairwise import cosine_distances

from pipeline.core.errors import InputError, ParamError
from pipeline.core.progress import Progress
from pipeline.preprocess.pca import check_rows


@dataclass(frozen=True)
class KMeansResult:
    centroids: np.ndarray  # float32 [k, D] unit (spherical k-means centroids)
    assignments: np.ndarray  # int64 [R]
    objective: float  # sum over rows of cos(row, its centroid)
    n_iter: int


@dataclass(frozen=True)
class CodebookResult:
    ks: np.ndarray  # int64 [K] every k searched
    silhouettes: np.ndarray  # float64 [K] (NaN where undefined: fewer than 2 clusters in the sample)
    n_clusters: int  # N_c
    centroids: np.ndarray  # float32 [N_c, D] S_j = mean of the member rows (paper eq.)
    centroids_unit: np.ndarray  # float32 [N_c, D] L2-normalised S_j
    assignments: np.ndarray  # int64 [R] cluster of each row for k = N_c
    silhouette_rows: np.ndarray  # int64 [n] rows the silhouette was computed on


def _unit_rows(features: np.ndarray) -> np.ndarray:
    x = check_rows(features, "features")
    norms = np.linalg.norm(x.astype(np.float64), axis=1)
    if (norms == 0).any():
        raise InputError(f"features: {int((norms == 0).sum())} of {x.shape[0]} rows are all zero (no direction)")
    return (x / norms[:, None]).astype(np.float32)


def _kmeanspp(x: torch.Tensor, k: int, rng: np.random.Generator) -> torch.Tensor:
    """Greedy k-means++ seeds on unit rows x [R, D] -> [k, D]; D(x) = 2 - 2 cos to the nearest seed.

    Each step draws 2 + ln k candidates with probability ~ D(x) and keeps the one that lowers the summed D most
    (Arthur & Vassilvitskii's greedy variant, scikit-learn's default). Why: with one candidate per step, k = 14 on
    a 14-object scene settled in a local optimum that merged two objects (silhouette 0.61 against the true
    partition's 0.68), so the silhouette search picked too few codes; the greedy seeds found the true partition."""
    r = x.shape[0]
    trials = 2 + int(math.log(k))
    first = int(rng.integers(r))
    centers = [x[first]]
    d2 = (2 - 2 * (x @ x[first])).clamp_min(0).double()  # [R]
    for _ in range(1, k):
        p = d2.cpu().numpy()
        total = p.sum()
        cand = rng.choice(r, size=trials, p=p / total) if total > 0 else rng.integers(r, size=trials)  # [t]
        dc = (2 - 2 * (x[torch.as_tensor(cand, device=x.device)] @ x.T)).clamp_min(0).double()  # [t, R]
        nd = torch.minimum(d2[None], dc)  # [t, R]
        best = int(nd.sum(dim=1).argmin())
        centers.append(x[int(cand[best])])
        d2 = nd[best]
    return torch.stack(centers)  # [k, D]


def _cluster_sums(x: torch.Tensor, a: torch.Tensor, k: int) -> torch.Tensor:
    """[k, D] sums of the rows of each cluster as a one-hot matmul: deterministic (no atomics) and, on a busy
    CPU, much faster than index_add_ (whose OpenMP barrier stalls when cores are shared)."""
    onehot = torch.nn.functional.one_hot(a, k).to(x.dtype)  # [R, k]
    return onehot.T @ x


def spherical_kmeans(features: np.ndarray, k: int, n_init: int = 4, max_iter: int = 100, tol: float = 1e-6,
                     seed: int = 0, device: str | torch.device = "cpu") -> KMeansResult:
    """Spherical k-means of the rows of features [R, D] (normalised first). Stops when the summed squared
    centroid shift is <= tol."""
    x = torch.as_tensor(_unit_rows(features), device=device)  # [R, D]
    r = x.shape[0]
    if not 1 <= k <= r:
        raise ParamError(f"k: must be in [1, {r}] (rows), got {k}")
    best: KMeansResult | None = None
    for init in range(n_init):
        rng = np.random.default_rng([seed, k, init])
        c = _kmeanspp(x, k, rng)  # [k, D]
        it = 0
        for it in range(1, max_iter + 1):
            sim = x @ c.T  # [R, k]
            best_sim, a = sim.max(dim=1)  # [R]
            counts = torch.bincount(a, minlength=k)  # [k]
            sums = _cluster_sums(x, a, k)  # [k, D]
            for j in torch.nonzero(counts == 0).squeeze(1).tolist():  # re-seed empty clusters, farthest row first
                far = int(torch.argmin(best_sim))
                sums[j] = x[far]
                best_sim[far] = 2.0  # not picked twice
            new = torch.nn.functional.normalize(sums, dim=1)
            shift = float(((new - c) ** 2).sum())
            c = new
            if shift <= tol:
                break
        sim = x @ c.T
        best_sim, a = sim.max(dim=1)
        res = KMeansResult(c.cpu().numpy().astype(np.float32), a.cpu().numpy().astype(np.int64),
                           float(best_sim.double().sum()), it)
        if best is None or res.objective > best.objective:
            best = res
    assert best is not None
    return best


def check_search(k_min: int, k_max: int, silhouette_sample: int, n_init: int) -> None:
    """The settings checks that need no data (the stage runs them on params.yaml before any store is opened)."""
    if k_min < 2:
        raise ParamError(f"codebook.k_min: must be >= 2, got {k_min}")
    if k_min > k_max:
        raise ParamError(f"codebook.k_min: {k_min} is larger than k_max {k_max}")
    if silhouette_sample < 2:
        raise ParamError(f"codebook.silhouette_sample: must be >= 2, got {silhouette_sample}")
    if n_init < 1:
        raise ParamError(f"codebook.n_init: must be >= 1, got {n_init}")


def build_codebook(features: np.ndarray, k_min: int, k_max: int, n_init: int = 4, max_iter: int = 100,
                   tol: float = 1e-6, silhouette_sample: int = 10000, seed: int = 0,
                   device: str | torch.device = "cpu") -> CodebookResult:
    """Search k in [k_min, k_max], keep the k of the best silhouette (ties: the smaller k), codebook = means."""
    check_search(k_min, k_max, silhouette_sample, n_init)  # before the features are read
    x = _unit_rows(features)  # [R, D] also validates
    r = x.shape[0]
    if k_max > r:
        raise ParamError(f"codebook.k_max: {k_max} is larger than the number of feature rows {r}")
    rng = np.random.default_rng([seed, 0x5111])
    rows = np.arange(r) if r <= silhouette_sample else np.sort(rng.choice(r, silhouette_sample, replace=False))
    dist = cosine_distances(x[rows])  # [n, n] float32, computed once for every k
    ks = np.arange(k_min, k_max + 1, dtype=np.int64)
    scores = np.full(len(ks), np.nan)
    runs: dict[int, KMeansResult] = {}
    prog = Progress(len(ks), "codebook k-means")
    for i, k in enumerate(ks.tolist()):
        run = spherical_kmeans(x, k, n_init=n_init, max_iter=max_iter, tol=tol, seed=seed, device=device)
        runs[k] = run
        lab = run.assignments[rows]
        n_lab = len(np.unique(lab))
        if 2 <= n_lab <= len(rows) - 1:
            scores[i] = float(silhouette_score(dist, lab, metric="precomputed"))
        prog.update(1, k=k, silhouette=float(scores[i]))
    prog.close()
    best_i = int(np.nanargmax(scores)) if np.isfinite(scores).any() else 0
    n_c = int(ks[best_i])
    a = runs[n_c].assignments
    raw = torch.as_tensor(np.asarray(features, dtype=np.float64))  # [R, D]
    sums = torch.zeros((n_c, raw.shape[1]), dtype=torch.float64).index_add_(0, torch.as_tensor(a), raw).numpy()
    counts = np.bincount(a, minlength=n_c).astype(np.float64)
    means = sums / np.maximum(counts, 1)[:, None]  # [N_c, D]; an empty cluster (not possible after re-seeding) -> 0
    unit = means / np.maximum(np.linalg.norm(means, axis=1, keepdims=True), 1e-12)
    return CodebookResult(ks, scores, n_c, means.astype(np.float32), unit.astype(np.float32), a, rows.astype(np.int64))
