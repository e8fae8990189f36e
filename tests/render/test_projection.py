"""Projection: means2d/conics/depths as gsplat's torch reference; radii and culling as its CUDA kernel."""

from __future__ import annotations

import math

import pytest
import torch

from pipeline.render.projection import ALPHA_THRESHOLD, covariances, project_gaussians, quat_to_rotmat
from pipeline.render.testing import random_scene

gs_torch = pytest.importorskip("gsplat.cuda._torch_impl")
gs_utils = pytest.importorskip("gsplat.utils")

KW = dict(eps2d=0.3, near_plane=0.01, far_plane=1e10, radius_clip=0.0)


def _project(s, **over):
    kw = {**KW, **over}
    return project_gaussians(s.means, s.quats, s.scales, s.opacities, s.viewmats, s.Ks, s.width, s.height, **kw)


def test_rotations_and_covariances_match_gsplat() -> None:
    g = torch.Generator().manual_seed(0)
    quats = torch.randn(30, 4, generator=g, dtype=torch.float64) * 3  # not unit
    scales = torch.rand(30, 3, generator=g, dtype=torch.float64) + 0.1
    rot = quat_to_rotmat(quats)
    torch.testing.assert_close(rot, gs_utils.normalized_quat_to_rotmat(quats / quats.norm(dim=-1, keepdim=True)))
    torch.testing.assert_close(rot @ rot.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(30, 3, 3))
    cov, _ = gs_torch._quat_scale_to_covar_preci(quats, scales, compute_preci=False)
    torch.testing.assert_close(covariances(quats, scales), cov, rtol=1e-12, atol=1e-12)


def test_means_conics_depths_match_gsplat_torch_reference() -> None:
    s = random_scene(300, n_cameras=3, spread=1.5, seed=1, dtype=torch.float64)
    proj = _project(s)
    cov, _ = gs_torch._quat_scale_to_covar_preci(s.quats, s.scales, compute_preci=False)
    _, m2, depths, conics, _ = gs_torch._fully_fused_projection(
        s.means, cov, s.viewmats, s.Ks, s.width, s.height, eps2d=0.3, near_plane=0.01, far_plane=1e10
    )
    v = proj.valid
    assert v.sum() > 300 and (~v).sum() > 100  # both kinds present
    torch.testing.assert_close(proj.means2d[v], m2[v], rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(proj.depths[v], depths[v], rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(proj.conics[v], conics[v], rtol=1e-9, atol=1e-9)
    assert torch.all(proj.means2d[~v] == 0) and torch.all(proj.conics[~v] == 0)


def test_radii_shape_dtype_and_opacity_aware_extent() -> None:
    s = random_scene(200, n_cameras=2, seed=2)
    proj = _project(s)
    assert proj.radii.shape == (2, 200, 2) and proj.radii.dtype == torch.int32
    # recompute one valid Gaussian by hand: ceil(min(3.33, sqrt(2 ln(o * 255))) * sqrt(cov2d_ii + eps2d))
    c, n = torch.nonzero(proj.valid)[0].tolist()
    a, b, cc = proj.conics[c, n].double().tolist()
    det = a * cc - b * b
    var_x, var_y = cc / det, a / det  # inverse of the conic = dilated covariance
    o = float(s.opacities[n])
    ext = min(3.33, math.sqrt(2 * math.log(o / ALPHA_THRESHOLD)))
    assert proj.radii[c, n].tolist() == [math.ceil(ext * math.sqrt(var_x)), math.ceil(ext * math.sqrt(var_y))]


def _one(z: float, x: float = 0.0, opacity: float = 0.5, scale: float = 0.1):
    s = random_scene(1, seed=3)
    means = torch.tensor([[x, 0.0, z]])
    return project_gaussians(
        means, torch.tensor([[1.0, 0.0, 0.0, 0.0]]), torch.full((1, 3), scale), torch.tensor([opacity]),
        s.viewmats, s.Ks, s.width, s.height, **KW,
    )  # fmt: skip


def test_culling_rules() -> None:
    assert _one(4.0).valid.all()
    assert not _one(-4.0).valid.any()  # behind the camera
    assert not _one(0.005).valid.any()  # in front of the near plane (0.01)
    assert not _one(4.0, x=40.0).valid.any()  # far outside the image
    assert not _one(4.0, opacity=0.5 / 255).valid.any()  # opacity below 1/255
    assert _one(4.0, opacity=1.5 / 255).valid.all()
    s = random_scene(1, seed=3)
    far = project_gaussians(
        torch.tensor([[0.0, 0.0, 4.0]]), torch.tensor([[1.0, 0, 0, 0]]), torch.full((1, 3), 0.1),
        torch.tensor([0.5]), s.viewmats, s.Ks, s.width, s.height,
        eps2d=0.3, near_plane=0.01, far_plane=3.0, radius_clip=0.0,
    )  # fmt: skip
    assert not far.valid.any()  # beyond the far plane
    r = int(_one(4.0).radii.max())
    assert not _project_clip(r).valid.any() and _project_clip(r - 1).valid.all()  # radius_clip: <= clip culls


def _project_clip(clip: float):
    s = random_scene(1, seed=3)
    return project_gaussians(
        torch.tensor([[0.0, 0.0, 4.0]]), torch.tensor([[1.0, 0, 0, 0]]), torch.full((1, 3), 0.1),
        torch.tensor([0.5]), s.viewmats, s.Ks, s.width, s.height,
        eps2d=0.3, near_plane=0.01, far_plane=1e10, radius_clip=float(clip),
    )  # fmt: skip


def test_culled_entries_get_finite_zero_gradients() -> None:
    s = random_scene(50, spread=2.5, seed=4)
    means = s.means.clone().requires_grad_(True)
    means.data[0] = torch.tensor([0.0, 0.0, 0.0])  # exactly at the camera centre
    proj = project_gaussians(means, s.quats, s.scales, s.opacities, s.viewmats, s.Ks, s.width, s.height, **KW)
    (proj.means2d.sum() + proj.conics.sum() + proj.depths.sum()).backward()
    assert torch.isfinite(means.grad).all()
    culled = ~proj.valid[0]
    assert culled.sum() >= 2 and torch.all(means.grad[culled] == 0)
