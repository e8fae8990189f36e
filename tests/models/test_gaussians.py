from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.core.errors import InputError
from pipeline.models.gaussians import (
    GAUSSIAN_KEYS,
    camera_centres,
    gaussians_from_numpy,
    gaussians_to_numpy,
    init_gaussians,
    initial_points,
    knn_mean_dist,
    random_points_in_frusta,
    scene_scale_from_cameras,
    sh_dc_to_rgb,
)


def knn_reference(xyz: np.ndarray, k: int = 3, chunk: int = 64) -> np.ndarray:
    """Slow reference: chunked brute-force torch.cdist, drop the self match, RMS of k nearest."""
    x = torch.as_tensor(xyz, dtype=torch.float64)
    out = []
    for i in range(0, len(x), chunk):
        d = torch.cdist(x[i:i + chunk], x)  # [c, N]
        d[torch.arange(len(d)), torch.arange(i, i + len(d))] = float("inf")  # exclude self
        nn = torch.topk(d, k, largest=False).values  # [c, k]
        out.append(torch.sqrt((nn ** 2).clamp_min(1e-7).mean(1)))
    return torch.cat(out).numpy()


def look_at_w2c(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """OpenCV camera (x right, y down, z forward) at `centre` looking at `target`."""
    z = target - centre
    z = z / np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world
    w2c = np.eye(4)
    w2c[:3, :3] = R
    w2c[:3, 3] = -R @ centre
    return w2c.astype(np.float32)


def test_knn_matches_bruteforce_reference():
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(300, 3)).astype(np.float32)
    xyz[10] = xyz[11]  # a duplicate: distance 0 must not break the log
    got = knn_mean_dist(xyz)
    ref = knn_reference(xyz)
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-6)
    assert np.all(got > 0)


def test_knn_few_points_fallback():
    assert knn_mean_dist(np.zeros((1, 3)), fallback=0.5).tolist() == [0.5]
    two = knn_mean_dist(np.array([[0, 0, 0], [3, 4, 0]], np.float32))
    np.testing.assert_allclose(two, [5.0, 5.0], rtol=1e-6)


def test_camera_centres_and_scene_scale():
    centres = np.array([[2.0, 0, 0], [-2.0, 0, 0], [0, 2.0, 0], [0, -2.0, 0]])
    w2c = np.stack([look_at_w2c(c, np.zeros(3)) for c in centres])
    np.testing.assert_allclose(camera_centres(w2c), centres, atol=1e-5)
    assert scene_scale_from_cameras(w2c) == pytest.approx(1.1 * 2.0, rel=1e-5)
    assert scene_scale_from_cameras(w2c[:1]) == 1.0  # one camera: fallback, not 0


def test_random_points_lie_in_some_frustum_and_are_seeded():
    centres = np.array([[3.0, 0, 0.5], [0, 3.0, 0.5], [-3.0, 0, 0.5]])
    w2c = np.stack([look_at_w2c(c, np.zeros(3)) for c in centres])
    K = np.tile(np.array([[30.0, 0, 20], [0, 30.0, 15], [0, 0, 1]], np.float32), (3, 1, 1))
    pts = random_points_in_frusta(K, w2c, 40, 30, 500, 0.5, 6.0, torch.Generator().manual_seed(1))
    again = random_points_in_frusta(K, w2c, 40, 30, 500, 0.5, 6.0, torch.Generator().manual_seed(1))
    np.testing.assert_array_equal(pts, again)
    ph = np.concatenate([pts, np.ones((len(pts), 1), np.float32)], 1)
    inside_any = np.zeros(len(pts), bool)
    for v in range(3):
        cam = (w2c[v] @ ph.T).T[:, :3]
        z = cam[:, 2]
        uv = (K[v] @ cam.T).T
        u, w = uv[:, 0] / z, uv[:, 1] / z
        inside_any |= (z >= 0.5 - 1e-4) & (z <= 6.0 + 1e-4) & (u >= -1e-3) & (u <= 40 + 1e-3) & (w >= -1e-3) \
            & (w <= 30 + 1e-3)
    assert inside_any.all()


def test_initial_points_random_when_no_sparse_points(capsys):
    w2c = np.stack([look_at_w2c(np.array([3.0, 0, 0]), np.zeros(3))])
    K = np.array([[[30.0, 0, 20], [0, 30.0, 15], [0, 0, 1]]], np.float32)
    xyz, rgb = initial_points(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), K, w2c, 40, 30, 64,
                              (0.5, 5.0), torch.Generator().manual_seed(0))
    assert xyz.shape == (64, 3) and rgb.shape == (64, 3)
    assert rgb.min() >= 0 and rgb.max() <= 1
    assert "random" in capsys.readouterr().err
    # with sparse points they are used verbatim
    p = np.arange(6, dtype=np.float32).reshape(2, 3)
    xyz2, rgb2 = initial_points(p, np.array([[255, 0, 0], [0, 0, 255]], np.uint8), K, w2c, 40, 30, 64,
                                (0.5, 5.0), torch.Generator())
    np.testing.assert_array_equal(xyz2, p)
    np.testing.assert_allclose(rgb2[0], [1, 0, 0])


def test_init_gaussians_values_and_frozen_flag():
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(50, 3)).astype(np.float32)
    rgb = rng.uniform(size=(50, 3)).astype(np.float32)
    g = init_gaussians(xyz, rgb, sh_degree=2, init_opacity=0.1, init_sem_opacity=0.3)
    assert set(g.keys()) == set(GAUSSIAN_KEYS)
    assert all(len(g[k]) == 50 for k in GAUSSIAN_KEYS)
    assert g["shN"].shape == (50, 8, 3)
    np.testing.assert_allclose(torch.sigmoid(g["opacities"]).detach(), 0.1, rtol=1e-5)
    np.testing.assert_allclose(torch.sigmoid(g["sem_opacities"]).detach(), 0.3, rtol=1e-5)
    np.testing.assert_allclose(sh_dc_to_rgb(g["sh0"][:, 0]).detach(), rgb, atol=1e-6)
    np.testing.assert_allclose(torch.exp(g["scales"][:, 0]).detach(), knn_mean_dist(xyz), rtol=1e-5)
    assert torch.equal(g["quats"].detach(), torch.tensor([[1.0, 0, 0, 0]]).repeat(50, 1))
    assert all(p.requires_grad for p in g.values())
    fz = init_gaussians(xyz, rgb, sh_degree=0, frozen_means=True)
    assert not fz["means"].requires_grad and fz["scales"].requires_grad
    assert fz["shN"].shape == (50, 0, 3)


def test_numpy_round_trip_and_errors():
    xyz = np.random.default_rng(1).normal(size=(20, 3)).astype(np.float32)
    g = init_gaussians(xyz, np.full((20, 3), 0.5, np.float32), sh_degree=1)
    arrays = gaussians_to_numpy(g)
    g2 = gaussians_from_numpy(arrays)
    for k in GAUSSIAN_KEYS:
        assert torch.equal(g[k].detach(), g2[k].detach())
    bad = dict(arrays)
    del bad["sem_opacities"]
    with pytest.raises(InputError, match="sem_opacities"):
        gaussians_from_numpy(bad, source="stage1.zarr")
    bad = dict(arrays, scales=arrays["scales"][:5])
    with pytest.raises(InputError, match="scales"):
        gaussians_from_numpy(bad)


def test_parameters_never_alias_the_input_arrays():
    xyz = np.random.default_rng(2).normal(size=(10, 3)).astype(np.float32)
    keep = xyz.copy()
    g = init_gaussians(xyz, np.full((10, 3), 0.5, np.float32), sh_degree=0)
    with torch.no_grad():
        g["means"].add_(1.0)  # what Adam does
    np.testing.assert_array_equal(xyz, keep)
    arrays = gaussians_to_numpy(g)
    g2 = gaussians_from_numpy(arrays)
    with torch.no_grad():
        g2["means"].add_(1.0)
    np.testing.assert_array_equal(arrays["means"], keep + 1.0)
