"""The fused two-opacity rasterizer equals two single-opacity rasterizations: images, alphas, every gradient.

Without a GPU the Triton kernels run in Triton's interpreter (pipeline.render.fused sets TRITON_INTERPRET=1 when no
CUDA device exists), so scenes stay tiny: 32x32 images (four 16x16 tiles), tens of Gaussians, one tile of hundreds.
On a CUDA machine the same tests run the compiled kernels on CUDA tensors; there the fused backend projects with
gsplat (built with -use_fast_math) and the reference with our torch projection, so the bounds are those of
tests/render/test_gpu_gsplat.py (|diff| p99.9 <= 1e-4 and max <= 2e-2, gradients rel L2 <= 1e-3).
"""

from __future__ import annotations

import pytest
import torch

from pipeline.core.errors import ParamError
from pipeline.render import rasterize
from pipeline.render.fused import INTERPRET, FusedComposite, tile_lists
from pipeline.render.projection import project_gaussians
from pipeline.render.reference import rasterize_reference
from pipeline.render.testing import crowd_tile, random_scene, semantic_inputs
from pipeline.render.torch_backend import composite

DEV = "cuda" if torch.cuda.is_available() and not INTERPRET else "cpu"
SMALL = (0.01, 0.05)  # scales that keep footprints inside one tile
GRAD_TOL = 1e-4 if DEV == "cpu" else 1e-3


def _close(a: torch.Tensor, b: torch.Tensor, what: str) -> None:
    """Images/alphas agree: to float32 rounding on CPU, to gsplat-vs-torch projection rounding on CUDA."""
    assert a.shape == b.shape, what
    d = (a.float() - b.float()).abs().flatten()
    if DEV == "cpu":
        assert float(d.max()) <= 2e-5, f"{what}: max |diff| {float(d.max()):.2e}"
    else:
        assert float(d.quantile(0.999)) <= 1e-4 and float(d.max()) <= 2e-2, f"{what}: max |diff| {float(d.max()):.2e}"


# name -> (random_scene kwargs, d, semantic mode, crowd: (n_in, x0, y0, size) or None)
CASES = {
    "random_d16_bg": (dict(n=40), 16, "random", None),
    "higher_d8": (dict(n=40), 8, "higher", None),
    "lower_d32": (dict(n=40, background=False), 32, "lower", None),
    "empty_tiles_d16": (dict(n=30, scale_range=SMALL), 16, "random", (30, 2.0, 2.0, 11.0)),
    "crowded_tile_d16": (dict(n=320, scale_range=SMALL, opacity_range=(0.02, 0.3)), 16, "random",
                         (300, 1.0, 1.0, 14.0)),
    "opaque_early_stop_d8": (dict(n=120, opacity_range=(0.9, 1.0), scale_range=(0.1, 0.5)), 8, "higher", None),
    "clamped_alpha_d16": (dict(n=30, opacity_range=(0.9995, 1.0), scale_range=(0.1, 0.3)), 16, "lower", None),
    "sh3_2cams_d16": (dict(n=40, sh_degree=3, n_cameras=2), 16, "random", None),
    "odd_size_spread_d16": (dict(n=60, width=37, height=29, spread=2.5), 16, "random", None),
}


def _case(name: str, seed: int = 3):
    kw, d, mode, crowd = CASES[name]
    s = random_scene(**{"width": 32, "height": 32, **kw}, seed=seed)
    if crowd is not None:
        s = crowd_tile(s, *crowd, seed=seed)
    sem, codes = semantic_inputs(s.opacities, d, mode=mode, seed=seed)
    return s, sem, codes


def _joint(s, sem, codes, backend: str):
    """Render jointly, backprop random weights of all four outputs -> (outputs, leaf grads, means2d grad)."""
    leaves = [t.detach().clone().to(DEV).requires_grad_(True) for t in s.leaves() + [sem, codes]]
    means, quats, scales, opac, cols = leaves[:5]
    bg = leaves[5] if s.backgrounds is not None else None
    so, f = leaves[-2], leaves[-1]
    img, alpha, info = rasterize(means, quats, scales, opac, cols, s.viewmats.to(DEV), s.Ks.to(DEV), s.width,
                                 s.height, sh_degree=s.sh_degree, backgrounds=bg, backend=backend,
                                 sem_opacities=so, sem_colors=f)
    m2 = [info["means2d"]] + ([info["sem_info"]["means2d"]] if "sem_info" in info else [])
    for t in m2:
        t.retain_grad()
    outs = [img, alpha, info["sem_render"], info["sem_alphas"]]
    g = torch.Generator().manual_seed(0)
    loss = sum((o * torch.randn(o.shape, generator=g).to(DEV)).sum() for o in outs)
    loss.backward()
    m2_grad = sum(t.grad for t in m2 if t.grad is not None)
    return [o.detach() for o in outs], [t.grad for t in leaves], m2_grad


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm().clamp_min(1e-12))


@pytest.mark.parametrize("name", list(CASES))
def test_fused_equals_two_torch_passes(name: str) -> None:
    s, sem, codes = _case(name)
    out_f, grads_f, m2_f = _joint(s, sem, codes, "fused")
    out_t, grads_t, m2_t = _joint(s, sem, codes, "torch")
    for what, a, b in zip(["rgb", "alpha", "ld", "alpha_s"], out_f, out_t):
        _close(a, b, what)
    names = ["means", "quats", "scales", "opacities", "colors"] + (["backgrounds"] if s.backgrounds is not None
                                                                    else []) + ["sem_opacities", "ld_codes"]
    for n, a, b in zip(names, grads_f, grads_t):
        assert a is not None and b is not None, n
        assert float(b.abs().max()) > 0, f"{n}: reference gradient is zero (the case exercises nothing)"
        assert _rel(a, b) < GRAD_TOL, f"{n}: rel err {_rel(a, b):.2e}"
    assert _rel(m2_f, m2_t) < GRAD_TOL, f"means2d: rel err {_rel(m2_f, m2_t):.2e}"


def test_case_properties() -> None:
    """The scenes exercise what they are named for: empty tiles, a long list, both opacity orders."""
    for name, want in [("empty_tiles_d16", "empty"), ("crowded_tile_d16", "crowded")]:
        s, sem, _ = _case(name)
        op = torch.maximum(s.opacities, sem)
        p = project_gaussians(s.means, s.quats, s.scales, op, s.viewmats, s.Ks, s.width, s.height, eps2d=0.3,
                              near_plane=0.01, far_plane=1e10, radius_clip=0.0)
        _, offs, _, _ = tile_lists(p.means2d, p.radii, p.depths, s.width, s.height, use_gsplat=False)
        per_tile = offs[1:] - offs[:-1]  # [n_tiles]
        if want == "empty":
            assert int((per_tile == 0).sum()) >= 2
        else:
            assert int(per_tile.max()) >= 250
    s, sem, _ = _case("higher_d8")
    assert bool((sem > s.opacities).all())
    s, sem, _ = _case("lower_d32")
    assert bool((sem < s.opacities).all())


@pytest.mark.parametrize("d,rows", [(8, 16), (16, 4), (32, 1)])
def test_composite_gradients_every_input(d: int, rows: int) -> None:
    """FusedComposite's own gradients (means2d, conics, both opacities, colours, codes) vs two torch composites
    over the same projection and tile order; rows = pixel rows per program (16: a whole tile, 1: sixteen programs
    share one tile list)."""
    s = random_scene(50, width=32, height=32, seed=d)
    sem, codes = semantic_inputs(s.opacities, d, mode="random", seed=d)
    op = torch.maximum(s.opacities, sem)
    p = project_gaussians(s.means, s.quats, s.scales, op, s.viewmats, s.Ks, s.width, s.height, eps2d=0.3,
                          near_plane=0.01, far_plane=1e10, radius_clip=0.0)
    base = [p.means2d, p.conics, s.opacities, sem, s.colors[None], codes, s.backgrounds]

    def grads(fused: bool):
        xs = [t.detach().clone().to(DEV).requires_grad_(True) for t in base]
        m2, con, o, so, col, f, bg = xs
        if fused:
            ids, offs, tw, _ = tile_lists(m2.detach(), p.radii.to(DEV), p.depths.to(DEV), 32, 32, use_gsplat=False)
            outs = FusedComposite.apply(m2, con, o, so, col, f, bg, ids, offs, 32, 32, tw, 16, 4, "ieee", rows)
        else:
            from pipeline.render.projection import Projected

            pr = Projected(m2, con, p.depths.to(DEV), p.radii.to(DEV))
            rgb, a, _ = composite(pr, o[None], col, bg, 32, 32)
            ld, a_s, _ = composite(pr, so[None], f[None], None, 32, 32)
            outs = (rgb, a, ld, a_s)
        g = torch.Generator().manual_seed(1)
        sum((y * torch.randn(y.shape, generator=g).to(DEV)).sum() for y in outs).backward()
        return [x.grad for x in xs]

    for n, a, b in zip(["means2d", "conics", "opacities", "sem_opacities", "colors", "codes", "bg"],
                       grads(True), grads(False)):
        assert _rel(a, b) < GRAD_TOL, f"{n}: rel err {_rel(a, b):.2e}"


def test_fused_equals_dense_reference() -> None:
    """Against the slow dense oracle (render/reference.py) too, for the images and the leaf gradients."""
    s, sem, codes = _case("random_d16_bg", seed=7)
    out_f, grads_f, _ = _joint(s, sem, codes, "fused")
    leaves = [t.detach().clone().requires_grad_(True) for t in s.leaves() + [sem, codes]]
    img, alpha, _ = rasterize_reference(*leaves[:5], s.viewmats, s.Ks, 32, 32, backgrounds=leaves[5])
    ld, alpha_s, _ = rasterize_reference(leaves[0], leaves[1], leaves[2], leaves[6], leaves[7], s.viewmats, s.Ks,
                                         32, 32, backgrounds=torch.zeros(1, codes.shape[1]))
    g = torch.Generator().manual_seed(0)
    refs = [img, alpha, ld, alpha_s]
    sum((o * torch.randn(o.shape, generator=g)).sum() for o in refs).backward()
    for what, a, b in zip(["rgb", "alpha", "ld", "alpha_s"], out_f, refs):
        _close(a.cpu(), b.detach(), what)
    for a, b in zip(grads_f, [t.grad for t in leaves]):
        assert _rel(a.cpu(), b) < GRAD_TOL


def test_fused_rgb_only_equals_torch() -> None:
    """backend='fused' without LD codes is a plain rasterizer (the LD half compiled out)."""
    s = random_scene(40, width=32, height=32, n_cameras=2, seed=5)
    res = {}
    for backend in ("fused", "torch"):
        leaves = [t.detach().clone().to(DEV).requires_grad_(True) for t in s.leaves()]
        img, alpha, info = rasterize(*leaves[:5], s.viewmats.to(DEV), s.Ks.to(DEV), 32, 32, backgrounds=leaves[5],
                                     backend=backend)
        assert "sem_render" not in info
        (img.square().sum() + alpha.sum()).backward()
        res[backend] = (img.detach(), alpha.detach(), info["radii"], [t.grad for t in leaves])
    f, t = res["fused"], res["torch"]
    _close(f[0], t[0], "rgb")
    _close(f[1], t[1], "alpha")
    if DEV == "cpu":  # the same projection code; on CUDA gsplat's may round a radius the other way
        assert torch.equal(f[2], t[2])
    for a, b in zip(f[3], t[3]):
        assert _rel(a, b) < GRAD_TOL


def test_no_visible_gaussian() -> None:
    """Every Gaussian behind the camera: no intersections, background-only images, zero gradients."""
    s, sem, codes = _case("random_d16_bg")
    means = s.means.clone()
    means[:, 2] = -3.0
    leaves = [t.clone().requires_grad_(True) for t in (s.opacities, sem, codes)]
    img, alpha, info = rasterize(means.to(DEV), s.quats.to(DEV), s.scales.to(DEV), leaves[0].to(DEV),
                                 s.colors.to(DEV), s.viewmats.to(DEV), s.Ks.to(DEV), 32, 32,
                                 backgrounds=s.backgrounds.to(DEV), backend="fused",
                                 sem_opacities=leaves[1].to(DEV), sem_colors=leaves[2].to(DEV))
    assert info["flatten_ids"].numel() == 0
    torch.testing.assert_close(img, s.backgrounds.to(DEV)[:, None, None, :].expand_as(img))
    assert float(alpha.detach().abs().max()) == 0 and float(info["sem_render"].detach().abs().max()) == 0
    (img.sum() + info["sem_render"].sum() + info["sem_alphas"].sum()).backward()
    assert all(float(t.grad.abs().max()) == 0 for t in leaves)


def test_bad_joint_arguments() -> None:
    s, sem, codes = _case("higher_d8")
    with pytest.raises(ValueError, match="come together"):
        rasterize(*s.args(), sem_opacities=sem)
    with pytest.raises(ValueError, match="sem_colors"):
        rasterize(*s.args(), sem_opacities=sem, sem_colors=codes[:5])
    with pytest.raises(ParamError, match="absgrad"):
        rasterize(*s.args(), backend="fused", absgrad=True)
    with pytest.raises(ParamError, match="'fused'"):
        rasterize(*s.args(), backend="nope")


@pytest.mark.skipif(torch.cuda.is_available(), reason="the interpreter switch matters only without CUDA")
def test_triton_imported_before_the_switch_is_refused_in_one_line() -> None:
    """torchvision imports triton; imported before pipeline, triton's own helpers are compiled-mode functions that an
    interpreted kernel cannot call. The fused backend says so instead of failing deep inside the interpreter."""
    import os
    import subprocess
    import sys

    code = ("import torchvision, torch\n"
            "from pipeline.render.fused import _check_device\n"
            "from pipeline.core.errors import ParamError\n"
            "try:\n    _check_device(torch.zeros(1))\nexcept ParamError as e:\n    print('refused:', e)\n")
    env = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert "refused:" in out.stdout and "imported before TRITON_INTERPRET" in out.stdout, out.stdout + out.stderr
    ok = subprocess.run([sys.executable, "-c", "import pipeline, torchvision, torch\n" + code.split("\n", 1)[1]],
                        env=env, capture_output=True, text=True, timeout=300)
    assert ok.returncode == 0 and "refused" not in ok.stdout, ok.stdout + ok.stderr
