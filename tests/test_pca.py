from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.errors import InputError, ParamError
from pipeline.preprocess.pca import fit_pca, pca_inverse_transform, pca_transform


def _low_rank(rng, r=400, dim=64, rank=10):
    return (rng.normal(size=(r, rank)) @ rng.normal(size=(rank, dim)) * 0.1 + rng.normal(size=dim)).astype(np.float32)


def test_round_trip_of_low_rank_data():
    x = _low_rank(np.random.default_rng(0))
    model = fit_pca(x, dim=16)
    assert model.components.shape == (16, 64) and model.codes.shape == (400, 16)
    assert model.codes.dtype == np.float32 and model.mean.dtype == np.float32
    np.testing.assert_allclose(model.components @ model.components.T, np.eye(16), atol=1e-5)
    np.testing.assert_allclose(pca_inverse_transform(model, model.codes), x, atol=1e-5)
    np.testing.assert_allclose(model.codes, (x - model.mean) @ model.components.T, atol=1e-5)
    np.testing.assert_allclose(pca_transform(model, x), model.codes, atol=1e-5)
    assert model.explained_variance_ratio[:10].sum() == pytest.approx(1.0, abs=1e-5)
    assert (np.diff(model.explained_variance_ratio) <= 1e-7).all()


def test_deterministic():
    x = _low_rank(np.random.default_rng(1), rank=30)
    a, b = fit_pca(x, 16), fit_pca(x.copy(), 16)
    np.testing.assert_array_equal(a.components, b.components)
    np.testing.assert_array_equal(a.codes, b.codes)


def test_errors():
    x = _low_rank(np.random.default_rng(2), r=20)
    with pytest.raises(ParamError, match="dim"):
        fit_pca(x, dim=21)
    x[3, 5] = np.nan
    x[7, 0] = np.inf
    with pytest.raises(InputError, match="2 of 20 rows"):
        fit_pca(x, dim=4)
