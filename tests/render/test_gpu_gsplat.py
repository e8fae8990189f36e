"""On a GPU: our torch backend (run on CUDA) against gsplat 1.5.3's CUDA kernels, same inputs.

Tolerances. gsplat is float32 built with -use_fast_math (__expf, approximate rsqrt/division), accumulates
gradients with atomics in warp order, and sums colours in a different order than our batched matmuls.
So values differ by float32 rounding (~1e-6 relative) almost everywhere, and a pixel can differ by up
to ~1/255 of a colour where a rounding flips a discrete decision (alpha vs 1/255, T vs 1e-4, a radius
ceil). We therefore bound: the 99.9th percentile of |image diff| by 1e-4, its max by 2e-2 (a few flipped
decisions), radii equal for >= 99.9% of entries and never off by more than 1 pixel, and gradients by
relative L2 error <= 1e-3 (a flipped pixel moves a Gaussian's gradient, not the whole vector).
Run: `pytest -m gpu tests/render/test_gpu_gsplat.py -s` (prints the measured differences).
"""

from __future__ import annotations


import pytest
import torch

from pipeline.render import rasterize
from pipeline.render.testing import random_scene

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA (run on the device machine)"),
]

CASES = {
    "64x48_rgb_300": dict(n=300, width=64, height=48),
    "64x48_19ch_300_bg": dict(n=300, width=64, height=48, channels=19),
    "64x48_dense_opaque_600": dict(n=600, width=64, height=48, opacity_range=(0.9, 1.0), scale_range=(0.1, 0.5)),
    "256x192_rgb_3000_2cams": dict(n=3000, width=256, height=192, n_cameras=2),
    "256x192_sh3_3000": dict(n=3000, width=256, height=192, sh_degree=3),
    "256x192_19ch_2000_spread": dict(n=2000, width=256, height=192, channels=19, spread=1.5),
}
NAMES = ["means", "quats", "scales", "opacities", "colors", "backgrounds"]


def _run(scene, backend: str, absgrad: bool = False):
    leaves = [t.detach().clone().cuda().requires_grad_(True) for t in scene.leaves()]
    bg = leaves[5] if len(leaves) > 5 else None
    s = scene.to("cuda")
    img, alpha, info = rasterize(
        *leaves[:5], s.viewmats, s.Ks, s.width, s.height,
        sh_degree=s.sh_degree, backgrounds=bg, backend=backend, absgrad=absgrad,
    )  # fmt: skip
    info["means2d"].retain_grad()
    g = torch.Generator(device="cuda").manual_seed(0)
    w_img = torch.randn(img.shape, generator=g, device="cuda")
    w_alpha = torch.randn(alpha.shape, generator=g, device="cuda")
    ((img * w_img).sum() + (alpha * w_alpha).sum()).backward()
    grads = {n: t.grad for n, t in zip(NAMES, leaves)}
    grads["means2d"] = info["means2d"].grad
    return img.detach(), alpha.detach(), info, grads


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm().clamp_min(1e-30))


@pytest.mark.parametrize("name", list(CASES))
def test_torch_backend_matches_gsplat(name: str) -> None:
    scene = random_scene(**CASES[name], seed=31)
    img_g, alpha_g, info_g, grads_g = _run(scene, "gsplat")
    img_t, alpha_t, info_t, grads_t = _run(scene, "torch")
    assert "isect_ids" in info_g and "isect_ids" not in info_t  # really two different backends

    d_img = (img_t - img_g).abs().flatten()
    d_alpha = (alpha_t - alpha_g).abs().flatten()
    r_g, r_t = info_g["radii"], info_t["radii"]
    assert r_g.shape == r_t.shape and r_g.dtype == r_t.dtype == torch.int32
    radii_equal = float((r_g == r_t).float().mean())
    both = (r_g > 0).all(-1) & (r_t > 0).all(-1)
    line = (
        f"[{name}] image max {d_img.max():.2e} p99.9 {d_img.quantile(0.999):.2e} mean {d_img.mean():.2e} | "
        f"alpha max {d_alpha.max():.2e} p99.9 {d_alpha.quantile(0.999):.2e} | radii equal {radii_equal:.5f} | "
        f"means2d max {(info_t['means2d'] - info_g['means2d'])[both].abs().max():.2e} | grad rel L2: "
        + ", ".join(f"{k} {_rel(grads_t[k], grads_g[k]):.1e}" for k in grads_g if grads_g[k] is not None)
    )
    print(line)
    assert d_img.quantile(0.999) <= 1e-4 and d_img.max() <= 2e-2
    assert d_alpha.quantile(0.999) <= 1e-4 and d_alpha.max() <= 2e-2
    assert radii_equal >= 0.999 and (r_g - r_t).abs().max() <= 1
    torch.testing.assert_close(info_t["means2d"][both], info_g["means2d"][both], rtol=1e-4, atol=1e-3)
    torch.testing.assert_close(info_t["depths"][both], info_g["depths"][both], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(info_t["conics"][both], info_g["conics"][both], rtol=1e-3, atol=1e-5)
    for key in ["means", "quats", "scales", "opacities", "colors", "means2d"]:
        assert _rel(grads_t[key], grads_g[key]) <= 1e-3, key
    if grads_g["backgrounds"] is not None:
        assert _rel(grads_t["backgrounds"], grads_g["backgrounds"]) <= 1e-4


def test_absgrad_and_strategy_fields_match_gsplat() -> None:
    scene = random_scene(1000, width=128, height=96, seed=32)
    _, _, info_g, _ = _run(scene, "gsplat", absgrad=True)
    _, _, info_t, _ = _run(scene, "torch", absgrad=True)
    for key in ["width", "height", "n_cameras"]:
        assert info_g[key] == info_t[key], key
    assert info_g["gaussian_ids"] is None and info_t["gaussian_ids"] is None
    assert info_g["means2d"].shape == info_t["means2d"].shape
    rel = _rel(info_t["means2d"].absgrad, info_g["means2d"].absgrad)
    print(f"[absgrad] rel L2 {rel:.1e}")
    assert rel <= 1e-3


def test_auto_is_gsplat_on_cuda_and_empty_scene_works() -> None:
    s = random_scene(50, seed=33).to("cuda")
    _, _, info = rasterize(*s.args(), **s.kwargs())
    assert "isect_ids" in info  # auto -> gsplat on CUDA tensors
    e = random_scene(0, seed=33).to("cuda")
    img, alpha, info = rasterize(*e.args(), **e.kwargs(), backend="gsplat")
    assert torch.all(alpha == 0) and torch.equal(img, e.backgrounds[:, None, None, :].expand_as(img))

