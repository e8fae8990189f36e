"""Ray casting: vectorised intersections vs the scalar reference, culled vs unculled casting, presets sanity."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.synth import SynthConfig, build_scene, cast, lerf_cameras, render_view
from pipeline.synth.geometry import Material, Primitive, intersect, intersect_ref, local_normal, rot_zyx
from pipeline.synth.render import camera_rays

MAT = Material((0.5, 0.5, 0.5), "solid")


def _prims() -> list[Primitive]:
    return [
        Primitive("ellipsoid", (0.1, -0.2, 0.3), (0.3, 0.3, 0.3), MAT),
        Primitive("ellipsoid", (0.0, 0.1, 0.0), (0.5, 0.2, 0.1), MAT, rot=rot_zyx(30, -20, 10)),
        Primitive("box", (0.2, 0.0, -0.1), (0.4, 0.1, 0.25), MAT, rot=rot_zyx(-40, 15, 5)),
        Primitive("cylinder", (-0.1, 0.2, 0.1), (0.2, 0.2, 0.35), MAT, rot=rot_zyx(10, 70, 0)),
    ]


@pytest.mark.parametrize("k", range(4))
def test_intersect_matches_scalar_reference(k: int) -> None:
    prim = _prims()[k]
    rng = np.random.default_rng(k)
    n = 400
    # half the rays aimed near the primitive from outside, some from inside, the rest random
    o = rng.normal(size=(n, 3)) * 1.5
    o[: n // 8] = prim.c + rng.normal(size=(n // 8, 3)) * 0.02  # origins inside
    tgt = prim.c + rng.normal(size=(n, 3)) * 0.3
    d = tgt - o
    d[n // 2:] = rng.normal(size=(n - n // 2, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    fast = np.concatenate([intersect(prim, o[i], d[i:i + 1]) for i in range(n)])  # shared-origin path
    batch = intersect(prim, o, d)  # per-ray-origin path
    ref = np.array([intersect_ref(prim, o[i], d[i]) for i in range(n)])
    hit = np.isfinite(ref)
    assert 0.2 < hit.mean() < 0.95  # the test rays exercise hits and misses
    for got in (fast, batch):
        np.testing.assert_array_equal(np.isfinite(got), hit)
        np.testing.assert_allclose(got[hit], ref[hit], rtol=1e-9, atol=1e-12)
    # hit points lie on the surface and the normal points away from the centre
    p = o[hit] + batch[hit, None] * d[hit]
    q = (p - prim.c) @ prim.R
    nl = local_normal(prim, q)
    np.testing.assert_allclose(np.linalg.norm(nl, axis=1), 1.0, atol=1e-12)
    assert (np.einsum("ij,ij->i", nl, q) > 0).all()


def test_axis_parallel_rays_hit_box() -> None:
    prim = Primitive("box", (0.0, 0.0, 0.0), (1.0, 1.0, 1.0), MAT)
    d = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    o = np.array([[0.5, 0.5, -3.0], [-3.0, 2.0, 0.0], [0.2, 5.0, 0.3]])
    np.testing.assert_allclose(intersect(prim, o, d), [2.0, np.inf, 4.0])


def test_culled_cast_equals_unculled_reference() -> None:
    cfg = SynthConfig(n_views=8, width=64, height=48)
    scene = build_scene("table_large")
    for cam in lerf_cameras(cfg)[:4]:
        a, b = cast(scene, cam, cull=True), cast(scene, cam, cull=False)
        np.testing.assert_array_equal(a.prim, b.prim)
        np.testing.assert_array_equal(a.t, b.t)


def test_camera_convention_and_depth() -> None:
    """OpenCV axes: the look-at point projects to the image centre region and has positive depth."""
    cfg = SynthConfig(n_views=6, width=80, height=60)
    scene = build_scene("table")
    for cam in lerf_cameras(cfg):
        eye, dirs, z_per_t = camera_rays(cam)
        centre_dir = dirs[30, 40]
        assert centre_dir[2] < 0  # cameras look down onto the table
        p = cam.w2c[:3, :3] @ np.array([0.0, 0.0, 0.04]) + cam.w2c[:3, 3]
        u, v = (cam.K @ p)[:2] / p[2]
        assert p[2] > 0 and abs(u - 40) < 12 and abs(v - 30) < 12
        rgb, ids, depth = render_view(scene, cam)
        assert rgb.dtype == np.uint8 and rgb.shape == (60, 80, 3)
        assert ids.dtype == np.uint16 and depth.dtype == np.float32
        hit = depth > 0
        # back-projecting depth reproduces the hit distance along the ray
        h = cast(scene, cam)
        np.testing.assert_allclose(depth[hit], (h.t * z_per_t)[hit], rtol=1e-6)


@pytest.mark.parametrize("preset,n", [("table", 8), ("table_large", 12), ("room", 11)])
def test_presets(preset: str, n: int) -> None:
    scene = build_scene(preset)
    assert sorted(scene.names) == list(range(1, n + 1))
    assert {p.object_id for p in scene.prims} - {0} == set(scene.all_names)
    if preset.startswith("table"):  # table and floor are segmented "stuff" with ids after the objects
        assert scene.stuff == {n + 1: "wooden table", n + 2: "tiled floor"}
    if preset.startswith("table"):
        names = list(scene.names.values())
        assert len(set(names)) == len(names)
        words = [w for nm in names for w in nm.split()]
        assert any(words.count(w) > 1 for w in ("red", "green"))  # shared words = near-miss queries


def test_every_object_visible_somewhere() -> None:
    cfg = SynthConfig(n_views=12, width=96, height=72, objects="table_large")
    scene = build_scene(cfg.objects)
    seen: set[int] = set()
    for cam in lerf_cameras(cfg):
        seen |= set(np.unique(render_view(scene, cam)[1]).tolist())
    assert seen == {0} | set(scene.all_names)
    assert math.isclose(cfg.fx, 96 / (2 * math.tan(math.radians(30))))
