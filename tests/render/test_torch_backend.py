"""The tiled torch backend equals the dense reference (forward and gradients) and returns gsplat's info."""

from __future__ import annotations

import pytest
import torch

from pipeline.core.errors import ParamError
from pipeline.render import rasterize, reference
from pipeline.render.inputs import per_camera_colors
from pipeline.render.projection import project_gaussians
from pipeline.render.reference import rasterize_reference
from pipeline.render.testing import random_scene
from pipeline.render.torch_backend import rasterize_torch

SCENES = {
    "rgb": dict(n=200),
    "one_channel": dict(n=150, channels=1, background=False),
    "19ch_3cams": dict(n=80, channels=19, n_cameras=3, width=40, height=30),
    "sh0": dict(n=150, sh_degree=0, n_cameras=2),
    "sh3": dict(n=150, sh_degree=3, n_cameras=2),
    "odd_size_spread": dict(n=200, width=37, height=29, spread=2.5),  # many behind/outside the image
    "dense_opaque": dict(n=300, opacity_range=(0.9, 1.0), scale_range=(0.1, 0.5)),  # early stop
    "clamped": dict(n=40, opacity_range=(0.9995, 1.0), scale_range=(0.1, 0.3)),  # the 0.999 alpha clamp
    "empty": dict(n=0, n_cameras=2),
}


@pytest.mark.parametrize("name", list(SCENES))
def test_forward_equals_reference(name: str) -> None:
    s = random_scene(**SCENES[name], seed=11)
    img, alpha, info = rasterize(*s.args(), **s.kwargs())
    ref_img, ref_alpha, ref_radii = rasterize_reference(*s.args(), **s.kwargs())
    C, N = s.viewmats.shape[0], s.means.shape[0]
    D = 3 if s.sh_degree is not None else s.colors.shape[-1]
    assert img.shape == (C, s.height, s.width, D) and alpha.shape == (C, s.height, s.width, 1)
    torch.testing.assert_close(img, ref_img, rtol=0, atol=1e-5)
    torch.testing.assert_close(alpha, ref_alpha, rtol=0, atol=1e-5)
    assert torch.equal(info["radii"], ref_radii)
    if name == "odd_size_spread":
        assert (s.means[:, 2] < 0).sum() > 5 and (~(info["radii"] > 0).all(-1)).sum() > 50
    if name == "empty":
        assert torch.all(alpha == 0) and torch.equal(img, s.backgrounds[:, None, None, :].expand_as(img))


def test_scenes_exercise_early_stop_and_clamp(monkeypatch: pytest.MonkeyPatch) -> None:
    """The rules the equality tests rely on are active in their scenes (else they would prove nothing)."""
    s = random_scene(**SCENES["dense_opaque"], seed=11)
    img, alpha, _ = rasterize(*s.args(), **s.kwargs())
    assert alpha.max() > 0.999  # several opaque layers: T went below 1e-3
    monkeypatch.setattr(reference, "T_EPS", 0.0)  # no early stop
    no_stop, _, _ = rasterize_reference(*s.args(), **s.kwargs())
    assert (no_stop - img).abs().max() > 1e-5
    monkeypatch.setattr(reference, "T_EPS", 1e-4)
    s = random_scene(**SCENES["clamped"], seed=11)
    img, _, _ = rasterize(*s.args(), **s.kwargs())
    monkeypatch.setattr(reference, "MAX_ALPHA", 1.0)
    no_clamp, _, _ = rasterize_reference(*s.args(), **s.kwargs())
    assert (no_clamp - img).abs().max() > 1e-5


@pytest.mark.parametrize("tile_size,budget", [(16, 1 << 21), (4, 1), (8, 3000)])
def test_tiling_and_batching_do_not_change_the_image(tile_size: int, budget: int) -> None:
    s = random_scene(250, n_cameras=2, width=41, height=23, seed=12)
    proj = project_gaussians(
        s.means, s.quats, s.scales, s.opacities, s.viewmats, s.Ks, s.width, s.height,
        eps2d=0.3, near_plane=0.01, far_plane=1e10, radius_clip=0.0,
    )  # fmt: skip
    cols = per_camera_colors(s.means, s.colors, s.viewmats, None, proj.valid)
    kw = dict(near_plane=0.01, far_plane=1e10, eps2d=0.3, radius_clip=0.0, backgrounds=s.backgrounds, absgrad=False)
    img, alpha, info = rasterize_torch(*s.args()[:4], cols, *s.args()[5:], proj=proj, tile_size=tile_size,
                                       element_budget=budget, **kw)  # fmt: skip
    ref_img, ref_alpha, _ = rasterize_reference(*s.args(), **s.kwargs())
    torch.testing.assert_close(img, ref_img, rtol=0, atol=1e-5)
    torch.testing.assert_close(alpha, ref_alpha, rtol=0, atol=1e-5)
    assert info["tile_size"] == tile_size


def _weighted_loss(img: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    w_img = torch.randn(img.shape, generator=g, dtype=img.dtype)
    w_alpha = torch.randn(alpha.shape, generator=g, dtype=img.dtype)
    return (img * w_img).sum() + (alpha * w_alpha).sum()


@pytest.mark.parametrize("name", ["rgb", "19ch_3cams", "sh3", "odd_size_spread", "dense_opaque", "clamped"])
def test_gradients_equal_reference_autograd(name: str) -> None:
    s = random_scene(**{**SCENES[name], "n": 40, "width": 32, "height": 24}, seed=13, dtype=torch.float64)
    leaves = [t.clone().requires_grad_(True) for t in s.leaves()]
    args = list(s.args())
    args[:5] = leaves[:5]
    bg = leaves[5] if len(leaves) > 5 else None
    ours = torch.autograd.grad(_weighted_loss(*rasterize(*args, sh_degree=s.sh_degree, backgrounds=bg)[:2]), leaves)
    ref = torch.autograd.grad(
        _weighted_loss(*rasterize_reference(*args, sh_degree=s.sh_degree, backgrounds=bg)[:2]), leaves
    )
    for label, a, b in zip(["means", "quats", "scales", "opacities", "colors", "backgrounds"], ours, ref):
        assert b.abs().max() > 0, label
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9 * float(b.abs().max()), msg=label)


def _gradcheck_scene(n: int, seed: int) -> list[torch.Tensor]:
    """Large, semi-transparent Gaussians in front of an 8x6 camera: every alpha is far from 1/255 and
    0.999 and T never nears 1e-4, so the function is smooth around the inputs and gradcheck is valid."""
    g = torch.Generator().manual_seed(seed)
    d = dict(dtype=torch.float64)
    means = torch.rand(n, 3, generator=g, **d) * torch.tensor([1.0, 0.8, 1.0], **d) - torch.tensor([0.5, 0.4, -3.0], **d)
    quats = torch.randn(n, 4, generator=g, **d)
    scales = 2.0 + torch.rand(n, 3, generator=g, **d)
    opac = 0.2 + 0.5 * torch.rand(n, generator=g, **d)
    colors = torch.rand(n, 3, generator=g, **d)
    bg = torch.rand(1, 3, generator=g, **d)
    return [means, quats, scales, opac, colors, bg]


@pytest.mark.parametrize("fn", [rasterize, rasterize_reference], ids=["torch_backend", "reference"])
def test_gradcheck_float64(fn) -> None:
    vm = torch.eye(4, dtype=torch.float64)[None]
    K = torch.tensor([[[6.0, 0.0, 4.0], [0.0, 6.0, 3.0], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    inputs = [t.requires_grad_(True) for t in _gradcheck_scene(4, seed=14)]

    def f(means, quats, scales, opac, colors, bg):
        img, alpha = fn(means, quats, scales, opac, colors, vm, K, 8, 6, backgrounds=bg)[:2]
        return img, alpha

    with torch.no_grad():
        _, alpha = f(*inputs)
    assert alpha.min() > 0.3 and alpha.max() < 0.99  # every Gaussian reaches every pixel, no early stop
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)


def test_gradcheck_sh_degree_3() -> None:
    vm = torch.eye(4, dtype=torch.float64)[None]
    vm[0, :3, 3] = torch.tensor([0.1, -0.05, 0.2], dtype=torch.float64)
    K = torch.tensor([[[6.0, 0.0, 4.0], [0.0, 6.0, 3.0], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    means, quats, scales, opac, _, bg = _gradcheck_scene(2, seed=15)
    coeffs = 0.2 * torch.randn(2, 16, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64) + 0.3
    inputs = [t.requires_grad_(True) for t in (means, quats, scales, opac, coeffs)]

    def f(means, quats, scales, opac, coeffs):
        return rasterize(means, quats, scales, opac, coeffs, vm, K, 8, 6, sh_degree=3, backgrounds=bg)[0]

    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)


def test_info_matches_gsplat_layout() -> None:
    """gsplat 1.5.3, packed=False (rendering.py / ProjectionEWA3DGSFused.cu): radii int32 [C, N, 2],
    means2d [C, N, 2], depths [C, N], conics [C, N, 3], opacities [C, N], gaussian_ids/camera_ids/batch_ids
    None, width/height/n_cameras/tile_size/tile_width/tile_height ints, n_batches 1."""
    s = random_scene(80, n_cameras=2, seed=16)
    _, _, info = rasterize(*s.args(), **s.kwargs())
    C, N = 2, 80
    shapes = {"radii": (C, N, 2), "means2d": (C, N, 2), "depths": (C, N), "conics": (C, N, 3), "opacities": (C, N)}
    for key, shape in shapes.items():
        assert tuple(info[key].shape) == shape, key
    assert info["radii"].dtype == torch.int32
    assert info["means2d"].dtype == info["depths"].dtype == info["conics"].dtype == torch.float32
    assert info["gaussian_ids"] is None and info["camera_ids"] is None and info["batch_ids"] is None
    assert (info["width"], info["height"], info["n_cameras"], info["n_batches"]) == (s.width, s.height, C, 1)
    assert info["tiles_per_gauss"].shape == (C, N) and info["tiles_per_gauss"].dtype == torch.int32
    assert info["isect_offsets"].shape == (C, info["tile_height"], info["tile_width"])


def test_means2d_grad_and_absgrad() -> None:
    s = random_scene(100, spread=1.5, seed=17)
    s.means.requires_grad_(True)
    img, alpha, info = rasterize(*s.args(), **s.kwargs(), absgrad=True)
    info["means2d"].retain_grad()  # what DefaultStrategy.step_pre_backward does
    _weighted_loss(img, alpha).backward()
    grad, absgrad = info["means2d"].grad, info["means2d"].absgrad
    assert grad.shape == absgrad.shape == (1, 100, 2)
    visible = (info["radii"] > 0).all(-1)
    assert torch.all(grad[~visible] == 0) and torch.all(absgrad[~visible] == 0)
    assert (grad[visible].abs() > 0).float().mean() > 0.5
    assert torch.all(absgrad >= grad.abs() - 1e-6)  # sum of |per-pixel| >= |sum|
    # one pixel only: the absolute gradient is the absolute gradient
    img, alpha, info = rasterize(*s.args(), **s.kwargs(), absgrad=True)
    info["means2d"].retain_grad()
    img[0, 20, 30].sum().backward()
    torch.testing.assert_close(info["means2d"].absgrad, info["means2d"].grad.abs())


def test_deterministic_on_cpu() -> None:
    s = random_scene(200, channels=5, seed=18)
    outs = []
    for _ in range(2):
        leaves = [t.clone().requires_grad_(True) for t in s.leaves()]
        img, alpha, _ = rasterize(*leaves[:5], *s.args()[5:], backgrounds=leaves[5])
        grads = torch.autograd.grad(_weighted_loss(img, alpha), leaves)
        outs.append([img, alpha, *grads])
    for a, b in zip(*outs):
        assert torch.equal(a, b)


def test_backend_choice_and_errors() -> None:
    s = random_scene(10, seed=19)
    a = rasterize(*s.args(), **s.kwargs(), backend="auto")[0]
    b = rasterize(*s.args(), **s.kwargs(), backend="torch")[0]
    assert torch.equal(a, b)
    with pytest.raises(ParamError, match="CUDA"):
        rasterize(*s.args(), **s.kwargs(), backend="gsplat")  # never reaches gsplat's JIT on CPU
    with pytest.raises(ParamError, match="backend"):
        rasterize(*s.args(), **s.kwargs(), backend="cuda")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="colors"):
        rasterize(*s.args()[:4], s.colors[:, None, :], *s.args()[5:])
    with pytest.raises(ValueError, match="backgrounds"):
        rasterize(*s.args(), backgrounds=torch.zeros(1, 4))
    with pytest.raises(ValueError, match="sh_degree"):
        rasterize(*s.args()[:4], torch.zeros(10, 4, 3), *s.args()[5:], sh_degree=2)
