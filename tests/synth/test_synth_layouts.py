"""Random table layouts (SynthConfig.layout), the 'table_mixed' preset, and label-frame selection."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from pipeline.core.errors import ParamError
from pipeline.scene.lerf import ImportConfig, split
from pipeline.synth import SynthConfig, build_scene, lerf_cameras, render_view, write_lerf_scene
from pipeline.synth.config import PRESET_KIND
from pipeline.synth.geometry import Primitive, intersect
from pipeline.synth.scenes import (
    LAYOUT_GAP,
    LERF_PRESETS,
    TABLE_HALF,
    TABLE_MARGIN,
    object_radii,
    random_placements,
    table_objects,
    table_poses,
)

LAYOUTS = range(1, 21)
STEP = 0.005  # footprint raster (metres)
WINDOW = 0.22  # half width of the raster window about an object's pivot


def _by_object(scene) -> dict[int, list[Primitive]]:
    return {k: [p for p in scene.prims if p.object_id == k] for k in scene.names}


def _footprints(scene, poses) -> tuple[dict[int, np.ndarray], np.ndarray, np.ndarray]:
    """(object id -> bool [Y, X] raster of its vertical projection, grid x, grid y): downward rays from above the
    table, cast within WINDOW of each object's pivot (wider than any object, so nothing is cut off)."""
    xs = np.arange(-0.7, 0.7, STEP) + STEP / 2
    ys = np.arange(-0.5, 0.5, STEP) + STEP / 2
    gx, gy = np.meshgrid(xs, ys)
    out = {}
    for (k, prims), (x, y, _) in zip(sorted(_by_object(scene).items()), poses):
        win = (np.abs(gx - x) < WINDOW) & (np.abs(gy - y) < WINDOW)
        o = np.stack([gx[win], gy[win], np.full(int(win.sum()), 1.0)], axis=1)
        d = np.tile([0.0, 0.0, -1.0], (len(o), 1))
        hit = np.zeros(len(o), bool)
        for p in prims:
            hit |= np.isfinite(intersect(p, o, d))
        m = np.zeros(gx.shape, bool)
        m[win] = hit
        assert not (hit & ((np.abs(o[:, 0] - x) > WINDOW - STEP) | (np.abs(o[:, 1] - y) > WINDOW - STEP))).any()
        out[k] = m
    return out, gx, gy


def test_layout_zero_is_the_hand_placed_scene() -> None:
    for preset in LERF_PRESETS:
        assert repr(build_scene(preset, 0)) == repr(build_scene(preset))
        assert table_poses(preset, 0) == [(o.x, o.y, o.yaw) for o in table_objects(preset)]
    assert SynthConfig().layout == 0


@pytest.mark.parametrize("preset", LERF_PRESETS)
def test_layout_is_deterministic_and_varies(preset: str) -> None:
    assert repr(build_scene(preset, 5)) == repr(build_scene(preset, 5))
    centres = {k: [p.center for p in build_scene(preset, k).prims] for k in (0, 1, 2, 3)}
    for a, b in itertools.combinations(centres, 2):
        assert centres[a] != centres[b], (a, b)
    poses = [table_poses(preset, k) for k in (1, 2)]
    for (x1, y1, _), (x2, y2, _) in zip(*poses):
        assert math.hypot(x1 - x2, y1 - y2) > 1e-6  # every object moved


@pytest.mark.parametrize("preset", LERF_PRESETS)
def test_layout_moves_objects_rigidly(preset: str) -> None:
    """Same names, ids, stuff, shapes and materials; each object's parts keep heights and horizontal spacing."""
    ref = build_scene(preset)
    ref_objs = _by_object(ref)
    for k in LAYOUTS:
        sc = build_scene(preset, k)
        assert sc.names == ref.names and sc.stuff == ref.stuff
        stuff = [p for p in sc.prims if p.object_id in sc.stuff]
        assert repr(stuff) == repr([p for p in ref.prims if p.object_id in ref.stuff])  # table and floor unmoved
        for oid, prims in _by_object(sc).items():
            r = ref_objs[oid]
            assert [(p.kind, p.size, p.material, p.tex_seed, p.center[2]) for p in prims] == \
                   [(p.kind, p.size, p.material, p.tex_seed, p.center[2]) for p in r]
            for (a, b), (ra, rb) in zip(itertools.combinations(prims, 2), itertools.combinations(r, 2)):
                assert math.isclose(math.dist(a.center[:2], b.center[:2]), math.dist(ra.center[:2], rb.center[:2]),
                                    abs_tol=1e-12)


@pytest.mark.parametrize("preset", LERF_PRESETS)
def test_layouts_do_not_overlap_and_stay_on_the_table(preset: str) -> None:
    radii = object_radii(table_objects(preset))
    lim_x, lim_y = TABLE_HALF[0] - TABLE_MARGIN, TABLE_HALF[1] - TABLE_MARGIN
    for k in LAYOUTS:
        poses = table_poses(preset, k)
        for (i, (xi, yi, _)), (j, (xj, yj, _)) in itertools.combinations(enumerate(poses), 2):
            assert math.hypot(xi - xj, yi - yj) >= radii[i] + radii[j] + LAYOUT_GAP - 1e-12, (k, i, j)
        for (x, y, _), r in zip(poses, radii):
            assert abs(x) + r <= lim_x + 1e-12 and abs(y) + r <= lim_y + 1e-12
        # independent of the bounding circles: rasterised footprints are disjoint and inside the margin
        fp, gx, gy = _footprints(build_scene(preset, k), poses)
        count = sum(m.astype(int) for m in fp.values())
        assert count.max() == 1, (preset, k)
        assert all(m.any() for m in fp.values())
        covered = count > 0
        assert np.abs(gx[covered]).max() <= lim_x + STEP and np.abs(gy[covered]).max() <= lim_y + STEP


def test_object_radius_bounds_the_footprint() -> None:
    """The bounding circle about the pivot contains the rasterised footprint (yaw 0 and a random yaw)."""
    for preset in LERF_PRESETS:
        sc = build_scene(preset, 7)
        fp, gx, gy = _footprints(sc, table_poses(preset, 7))
        radii = object_radii(table_objects(preset))
        for (oid, m), (x, y, _), r in zip(sorted(fp.items()), table_poses(preset, 7), radii):
            dist = np.hypot(gx[m] - x, gy[m] - y).max()
            assert r - 0.02 < dist <= r + STEP, (preset, oid, dist, r)  # tight, and never too small


def test_layout_that_cannot_fit_names_the_field() -> None:
    with pytest.raises(ParamError, match="'layout'"):
        random_placements(1, [0.3] * 4)  # each fits alone, four never do
    with pytest.raises(ParamError, match="'layout'"):
        random_placements(1, [0.5])  # wider than the usable table top
    assert random_placements(3, []) == []


def test_mixed_preset_names_share_words_both_ways() -> None:
    assert PRESET_KIND["table_mixed"] == "lerf"
    sc = build_scene("table_mixed")
    assert sorted(sc.names) == list(range(1, 10))
    assert sc.stuff == {10: "wooden table", 11: "tiled floor"}
    names = list(sc.names.values())
    assert set(names) == {"red apple", "green apple", "yellow banana", "blue mug", "yellow mug", "blue bowl",
                          "white plate", "stack of books", "red toy chair"}
    colour = {n: n.split()[0] for n in names if n != "stack of books"}
    noun = {n: n.split(maxsplit=1)[1] for n in colour}
    pairs = list(itertools.combinations(colour, 2))
    same_colour = [(a, b) for a, b in pairs if colour[a] == colour[b] and noun[a] != noun[b]]
    same_noun = [(a, b) for a, b in pairs if noun[a] == noun[b] and colour[a] != colour[b]]
    assert {colour[a] for a, _ in same_colour} == {"red", "yellow", "blue"}
    assert {noun[a] for a, _ in same_noun} == {"apple", "mug"}
    # objects of one noun are told apart by colour: their mean albedos are far apart
    rgb = {sc.names[oid]: np.mean([p.material.rgb for p in ps], axis=0) for oid, ps in _by_object(sc).items()}
    for a, b in same_noun:
        assert np.abs(rgb[a] - rgb[b]).max() > 0.3, (a, b)
    assert np.abs(rgb["blue mug"] - rgb["blue bowl"]).max() > 0.15  # two blues, still distinct


@pytest.mark.parametrize("preset,layout", [("table_mixed", 0), ("table_mixed", 2), ("table", 3)])
def test_every_object_visible_somewhere(preset: str, layout: int) -> None:
    cfg = SynthConfig(objects=preset, layout=layout, n_views=8, width=48, height=36).validate()
    sc = build_scene(cfg.objects, cfg.layout)
    seen: set[int] = set()
    for cam in lerf_cameras(cfg):
        seen |= set(np.unique(render_view(sc, cam)[1]).tolist())
    assert seen == {0} | set(sc.all_names)


def test_label_frames() -> None:
    assert SynthConfig().label_frames() == (5, 13, 21)
    assert SynthConfig(n_label_frames=3).label_frames() == (5, 13, 21)
    assert SynthConfig(n_label_frames=1).label_frames() == (13,)
    assert SynthConfig(n_label_frames=4).label_frames() == (4, 10, 16, 22)
    assert SynthConfig(n_views=3, n_label_frames=5).label_frames() == (1, 2, 3)
    for n in range(2, 40):
        for m in range(1, 9):
            fr = SynthConfig(n_views=n, n_label_frames=m).validate().label_frames()
            assert len(fr) == min(n, m) and 1 <= fr[0] and fr[-1] <= n and list(fr) == sorted(set(fr))
            if m <= n:  # evenly spread: gaps within one frame of n / m
                assert all(abs((b - a) - n / m) < 1 for a, b in zip(fr, fr[1:]))
    assert SynthConfig(label_stride=8).label_frames() == (1, 9, 17)
    assert SynthConfig(n_views=25, label_stride=8).label_frames() == (1, 9, 17, 25)
    assert SynthConfig(n_views=5, label_stride=1).label_frames() == (1, 2, 3, 4, 5)
    assert SynthConfig(n_views=5, label_stride=9).label_frames() == (1,)
    for n, s in itertools.product((5, 24, 31), (2, 3, 8)):
        _, held_out = split(n, ImportConfig(holdout_every=s))
        assert SynthConfig(n_views=n, label_stride=s).validate().label_frames() == tuple(
            (np.flatnonzero(held_out) + 1).tolist())  # the label frames are exactly the views training never saw
    assert SynthConfig(eval_frames=(7,)).label_frames() == (7,)


@pytest.mark.parametrize("field,value,extra", [
    ("layout", -1, {}), ("layout", 10_001, {}), ("layout", 1.0, {}), ("layout", True, {}),
    ("layout", 1, {"kind": "scannet", "objects": "room", "eval_frames": ()}),
    ("n_label_frames", 0, {}), ("n_label_frames", 2.0, {}), ("n_label_frames", 5, {"eval_frames": (2,)}),
    ("n_label_frames", 5, {"label_stride": 4}),
    ("label_stride", -1, {}), ("label_stride", None, {}), ("label_stride", 4, {"eval_frames": (2,)}),
    ("objects", "table_mixed", {"kind": "scannet", "eval_frames": ()}),
])
def test_new_fields_validation_names_the_field(field: str, value: object, extra: dict) -> None:
    cfg = SynthConfig(**{field: value, **extra})  # type: ignore[arg-type]
    with pytest.raises(ParamError, match=f"'{field}'"):
        cfg.validate()
    if cfg.kind == "lerf":
        with pytest.raises(ParamError):
            write_lerf_scene(Path("/nonexistent/never/written"), cfg)


def test_write_layout_scene(tmp_path: Path) -> None:
    cfg = SynthConfig(objects="table_mixed", layout=4, n_views=6, width=32, height=24, n_points=120, label_stride=3)
    a, b = tmp_path / "a", tmp_path / "b"
    s = write_lerf_scene(a, cfg)
    assert s.n_objects == 9 and s.n_label_frames == 2
    assert sorted(p.name for p in (a / "label").iterdir()) == [
        "frame_00001.jpg", "frame_00001.json", "frame_00004.jpg", "frame_00004.json"]
    objs = json.loads((a / "oracle" / "objects.json").read_text())["objects"]
    assert [o["name"] for o in objs] == list(build_scene("table_mixed").all_names.values())
    desc = json.loads((a / "scene.json").read_text())
    assert desc["config"]["layout"] == 4 and desc["config"]["label_stride"] == 3 and desc["label_frames"] == [1, 4]
    assert "n_label_frames" not in desc["config"]  # at its default: left out, as for scenes made before it existed
    write_lerf_scene(b, cfg)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert all((a / f).read_bytes() == (b / f).read_bytes() for f in files)
    # the placement depends on layout alone: another seed moves the cameras, not the objects
    c = tmp_path / "c"
    write_lerf_scene(c, SynthConfig(**{**cfg.__dict__, "seed": 9}))
    assert json.loads((c / "scene.json").read_text())["objects"] == desc["objects"]
    assert (c / "images" / "frame_00001.png").read_bytes() != (a / "images" / "frame_00001.png").read_bytes()
    d = tmp_path / "d"
    write_lerf_scene(d, SynthConfig(n_views=3, width=32, height=24, n_points=50))
    conf = json.loads((d / "scene.json").read_text())["config"]
    assert not {"layout", "n_label_frames", "label_stride"} & set(conf)


def test_label_scale_renders_label_frames_at_a_multiple(tmp_path):
    """label_scale 2: label JSON/JPG and oracle/label_masks at twice the image size, same view (the 2x id map
    pooled 2x2 agrees with the 1x id map on most pixels); images and oracle/masks stay at 1x."""
    import json

    import cv2

    from pipeline.synth import SynthConfig
    from pipeline.synth.lerf import write_lerf_scene

    cfg = SynthConfig(n_views=4, width=40, height=30, n_points=200, label_stride=2, label_scale=2)
    write_lerf_scene(tmp_path / "s", cfg)
    for f in (1, 3):
        stem = f"frame_{f:05d}"
        info = json.loads((tmp_path / "s" / "label" / f"{stem}.json").read_text())["info"]
        assert (info["width"], info["height"]) == (80, 60)
        big = cv2.imread(str(tmp_path / "s" / "oracle" / "label_masks" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        small = cv2.imread(str(tmp_path / "s" / "oracle" / "masks" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        assert big.shape == (60, 80) and small.shape == (30, 40)
        assert (big[::2, ::2] == small).mean() > 0.85 and len(set(np.unique(big)) & set(np.unique(small))) >= 3
        assert cv2.imread(str(tmp_path / "s" / "label" / f"{stem}.jpg")).shape[:2] == (60, 80)
    assert cv2.imread(str(tmp_path / "s" / "images" / "frame_00001.png")).shape[:2] == (30, 40)
    with pytest.raises(ParamError, match="label_scale"):
        SynthConfig(label_scale=0).validate()
