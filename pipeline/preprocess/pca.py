"""PCA of all language features, 512 -> d (paper appendix: d = 16); the codes supervise the feature field.

scikit-learn's PCA with svd_solver="full" (an exact LAPACK SVD with sklearn's sign convention, so deterministic),
fitted in float64; arrays are returned as float32.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sklearn.decomposition import PCA

from pipeline.core.errors import InputError, ParamError


@dataclass(frozen=True)
class PcaResult:
    components: np.ndarray  # float32 [d, D], orthonormal rows
    mean: np.ndarray  # float32 [D]
    explained_variance_ratio: np.ndarray  # float32 [d]
    codes: np.ndarray  # float32 [R, d] = (X - mean) @ components.T


def check_rows(x: np.ndarray, name: str) -> np.ndarray:
    """x as an array, checked to be a [R, D] matrix of finite rows (the PCA's and the codebook's input check)."""
    x = np.asarray(x)
    if x.ndim != 2:
        raise InputError(f"{name}: expected a [R, D] matrix, got shape {x.shape}")
    bad = int((~np.isfinite(x).all(axis=1)).sum())
    if bad:
        raise InputError(f"{name}: {bad} of {x.shape[0]} rows contain NaN/inf")
    return x


def fit_pca(features: np.ndarray, dim: int = 16) -> PcaResult:
    """Fit on every row of features [R, D] and return the model and the codes of those rows."""
    x = check_rows(features, "features").astype(np.float64)
    r, d_in = x.shape
    if not 1 <= dim <= min(r, d_in):
        raise ParamError(f"pca.dim: must be in [1, min(rows, D)] = [1, {min(r, d_in)}], got {dim}")
    pca = PCA(n_components=dim, svd_solver="full")
    codes = pca.fit_transform(x)  # [R, d]
    return PcaResult(pca.components_.astype(np.float32), pca.mean_.astype(np.float32),
                     pca.explained_variance_ratio_.astype(np.float32), codes.astype(np.float32))


def pca_transform(model: PcaResult, features: np.ndarray) -> np.ndarray:
    """float32 [R, d] codes (X - mean) @ components.T, computed in float64."""
    x = check_rows(features, "features").astype(np.float64)
    if x.shape[1] != model.mean.shape[0]:
        raise InputError(f"features: {x.shape[1]} columns, the PCA was fitted on {model.mean.shape[0]}")
    return ((x - model.mean.astype(np.float64)) @ model.components.astype(np.float64).T).astype(np.float32)


def pca_inverse_transform(model: PcaResult, codes: np.ndarray) -> np.ndarray:
    """float32 [R, D] = codes @ components + mean (the closest point of the PCA subspace)."""
    c = check_rows(codes, "codes").astype(np.float64)
    if c.shape[1] != model.components.shape[0]:
        raise InputError(f"codes: {c.shape[1]} columns, the PCA has {model.components.shape[0]} components")
    return (c @ model.components.astype(np.float64) + model.mean.astype(np.float64)).astype(np.float32)
