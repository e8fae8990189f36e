from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from sklearn.metrics import silhouette_score

from pipeline.core.errors import InputError, ParamError
from pipeline.preprocess.codebook import build_codebook, spherical_kmeans


def _clusters(rng, n_clusters=7, per=60, dim=64, spread=0.25):
    centers = rng.normal(size=(n_clusters, dim))
    centers /= np.linalg.norm(centers, axis=1, keepdims=True)
    x = np.repeat(centers, per, axis=0) + spread / np.sqrt(dim) * rng.normal(size=(n_clusters * per, dim))
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return x.astype(np.float32), np.repeat(np.arange(n_clusters), per)


def test_recovers_the_true_cluster_count():
    x, truth = _clusters(np.random.default_rng(0))
    cb = build_codebook(x, k_min=3, k_max=12, n_init=2, silhouette_sample=300, seed=0)
    assert cb.n_clusters == 7
    np.testing.assert_array_equal(cb.ks, np.arange(3, 13))
    assert cb.silhouettes.shape == (10,) and np.nanargmax(cb.silhouettes) == 4
    assert cb.centroids.shape == (7, 64) and cb.centroids.dtype == np.float32
    assert len(cb.silhouette_rows) == 300
    # clusters match the truth up to relabelling, and S_j is the plain mean of the members
    for j in range(7):
        members = cb.assignments == j
        assert len(np.unique(truth[members])) == 1
        np.testing.assert_allclose(cb.centroids[j], x[members].mean(0), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(cb.centroids_unit, axis=1), 1, atol=1e-6)


def test_deterministic_and_silhouette_matches_sklearn_cosine():
    x, _ = _clusters(np.random.default_rng(1), n_clusters=4, per=30, dim=16)
    a = build_codebook(x, 2, 6, seed=3, silhouette_sample=80)
    b = build_codebook(x, 2, 6, seed=3, silhouette_sample=80)
    np.testing.assert_array_equal(a.assignments, b.assignments)
    np.testing.assert_array_equal(a.silhouettes, b.silhouettes)
    run = spherical_kmeans(x, int(a.ks[1]), seed=3)
    rows = a.silhouette_rows
    direct = silhouette_score(x[rows], run.assignments[rows], metric="cosine")
    assert a.silhouettes[1] == pytest.approx(direct, abs=1e-5)


def test_spherical_kmeans_centroids_are_unit_and_assignments_nearest():
    x, _ = _clusters(np.random.default_rng(2), n_clusters=3, per=20, dim=8, spread=1.0)
    run = spherical_kmeans(x * 3.0, 3, seed=0)  # scale does not matter: rows are normalised
    np.testing.assert_allclose(np.linalg.norm(run.centroids, axis=1), 1, atol=1e-5)
    np.testing.assert_array_equal(run.assignments, (x @ run.centroids.T).argmax(1))


def test_parameter_and_input_errors():
    x, _ = _clusters(np.random.default_rng(3), n_clusters=2, per=5, dim=4)
    with pytest.raises(ParamError, match="k_min"):
        build_codebook(x, 1, 3)
    with pytest.raises(ParamError, match="k_min"):
        build_codebook(x, 5, 3)
    with pytest.raises(ParamError, match="k_max"):
        build_codebook(x, 2, 11)
    x[2, 1] = np.nan
    with pytest.raises(InputError, match="1 of 10 rows"):
        build_codebook(x, 2, 3)


class _Unreadable:
    """Features that must not be read: np.asarray of them fails the test."""

    def __array__(self, *args, **kwargs):
        raise AssertionError("the features were read before the settings were checked")


def test_settings_are_checked_before_the_features_are_read():
    with pytest.raises(ParamError, match=r"^codebook.k_min: 5 is larger than k_max 3$"):
        build_codebook(_Unreadable(), 5, 3)
    with pytest.raises(ParamError, match=r"^codebook.n_init: must be >= 1, got 0$"):
        build_codebook(_Unreadable(), 2, 3, n_init=0)


def test_stage_rejects_a_bad_k_range_in_one_line_before_opening_features(tmp_path, opengaff):
    import yaml

    root = Path(__file__).resolve().parents[1]
    doc = yaml.safe_load((root / "params.yaml").read_text())
    doc["profiles"]["demo"]["codebook"] = {"k_min": 9, "k_max": 4}
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(doc))
    # no data/ at all: opening features.zarr would be a StoreError (exit 1)
    code, _, err = opengaff("codebook", "demo", "--params", tmp_path / "params.yaml", "--root", tmp_path)
    assert code == 2 and err.splitlines() == ["opengaff: error: params.yaml: codebook.k_min: 9 is larger than k_max 4"]
    assert not (tmp_path / "data").exists()
