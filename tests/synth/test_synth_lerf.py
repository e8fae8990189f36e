"""LERF-OVS-layout writer: file layout, label polygons, COLMAP round trip, point labels, determinism, atomicity."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from PIL import Image

import pipeline.synth.lerf as lerf_mod
from pipeline.core.errors import ParamError
from pipeline.synth import SynthConfig, build_scene, lerf_cameras, render_view, write_lerf_scene, write_scene
from pipeline.synth.labels import frame_objects, rasterize_objects
from pipeline.synth.render import SynthCamera

CFG = SynthConfig()  # the default scene the demo pipeline runs on


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "synth_table"
    summary = write_lerf_scene(out, CFG)
    assert summary.n_views == CFG.n_views and summary.n_points == CFG.n_points and summary.n_objects == 8
    return out


def _read_ids(path: Path) -> np.ndarray:
    a = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert a is not None and a.dtype == np.uint16 and a.ndim == 2
    b = np.asarray(Image.open(path))
    np.testing.assert_array_equal(a, b.astype(np.uint16))  # Pillow and OpenCV agree on the 16-bit PNG
    return a


def test_layout(scene_dir: Path) -> None:
    names = sorted(p.name for p in (scene_dir / "images").iterdir())
    assert names == [f"frame_{i:05d}.png" for i in range(1, CFG.n_views + 1)]
    im = np.asarray(Image.open(scene_dir / "images" / names[0]))
    assert im.dtype == np.uint8 and im.shape == (CFG.height, CFG.width, 3)
    assert sorted(p.name for p in (scene_dir / "sparse" / "0").iterdir()) == sorted(
        ["cameras.bin", "images.bin", "points3D.bin", "rigs.bin", "frames.bin"])
    masks = sorted(p.name for p in (scene_dir / "oracle" / "masks").iterdir())
    assert masks == names
    objs = json.loads((scene_dir / "oracle" / "objects.json").read_text())
    assert list(objs) == ["objects"]
    assert [o["id"] for o in objs["objects"]] == list(range(1, 11))  # 8 objects + table + floor
    assert [o["name"] for o in objs["objects"]][8:] == ["wooden table", "tiled floor"]
    assert all(set(o) == {"id", "name"} for o in objs["objects"])
    assert {"red apple", "green apple", "blue mug", "red mug"} <= {o["name"] for o in objs["objects"]}
    labels = sorted(p.name for p in (scene_dir / "label").iterdir())
    assert labels == sorted([f"frame_{f:05d}.{e}" for f in CFG.label_frames() for e in ("json", "jpg")])
    desc = json.loads((scene_dir / "scene.json").read_text())
    assert desc["config"]["n_views"] == CFG.n_views and len(desc["objects"]) == 10


def test_label_json_format_and_polygons_rasterize_back(scene_dir: Path) -> None:
    names = {o["id"]: o["name"] for o in json.loads((scene_dir / "oracle" / "objects.json").read_text())["objects"]}
    worst = 1.0
    n_cat = 0
    for f in CFG.label_frames():
        stem = f"frame_{f:05d}"
        lab = json.loads((scene_dir / "label" / f"{stem}.json").read_text())
        assert lab["info"] == {"name": f"{stem}.jpg", "width": CFG.width, "height": CFG.height}
        jpg = np.asarray(Image.open(scene_dir / "label" / f"{stem}.jpg"))
        png = np.asarray(Image.open(scene_dir / "images" / f"{stem}.png"))
        assert jpg.shape == png.shape and np.abs(jpg.astype(int) - png).mean() < 6  # a JPEG copy of the frame
        for ob in lab["objects"]:
            assert set(ob) == {"category", "bbox", "segmentation"}
            seg = np.asarray(ob["segmentation"])
            assert seg.ndim == 2 and seg.shape[1] == 2 and len(seg) >= 1
            x1, y1, x2, y2 = ob["bbox"]
            assert x1 == seg[:, 0].min() and x2 == seg[:, 0].max() and y1 == seg[:, 1].min() and y2 == seg[:, 1].max()
        ids = _read_ids(scene_dir / "oracle" / "masks" / f"{stem}.png")
        got = rasterize_objects(lab["objects"], CFG.height, CFG.width)
        stuff = {"wooden table", "tiled floor"}  # segmented, never annotated
        present = {names[k] for k in np.unique(ids).tolist() if k and names[k] not in stuff}
        assert set(got) == present
        for oid, name in names.items():
            if name not in got:
                continue
            gt = ids == oid
            iou = (got[name] & gt).sum() / (got[name] | gt).sum()
            worst = min(worst, iou)
            n_cat += 1
    print(f"label polygons: min IoU over {n_cat} (frame, category) pairs = {worst:.4f}")
    assert n_cat >= 15 and worst >= 0.97


def test_occluded_object_gives_several_objects_of_one_category() -> None:
    ids = np.zeros((40, 60), np.uint16)
    ids[5:30, 5:55] = 6  # a plate ...
    ids[:, 25:35] = 3  # ... cut in two by a banana in front of it
    ids[12:18, 10:16] = 1  # ... with an apple fully inside the left part (a hole)
    objs = frame_objects(ids, {1: "red apple", 3: "yellow banana", 6: "white plate"})
    cats = [o["category"] for o in objs]
    assert cats.count("white plate") == 2 and cats.count("yellow banana") == 1 and cats.count("red apple") == 1
    got = rasterize_objects(objs, 40, 60)
    np.testing.assert_array_equal(got["white plate"], ids == 6)  # the hole survives the one-polygon format
    np.testing.assert_array_equal(got["red apple"], ids == 1)


def test_colmap_round_trip(scene_dir: Path) -> None:
    rec = pycolmap.Reconstruction(str(scene_dir / "sparse" / "0"))
    cams = lerf_cameras(CFG)
    assert rec.num_images() == CFG.n_views and len(rec.cameras) == 1
    cam = rec.cameras[1]
    assert cam.model.name == "PINHOLE" and (cam.width, cam.height) == (CFG.width, CFG.height)
    by_name = {im.name: im for im in rec.images.values()}
    for v, sc in enumerate(cams):
        im = by_name[f"frame_{v + 1:05d}.png"]
        assert im.image_id == v + 1
        np.testing.assert_allclose(rec.cameras[im.camera_id].calibration_matrix(), sc.K, atol=1e-6)
        w2c = np.eye(4)
        w2c[:3] = im.cam_from_world().matrix()
        np.testing.assert_allclose(w2c, sc.w2c, atol=1e-6)
    ids = sorted(rec.points3D.keys())
    assert ids == list(range(1, CFG.n_points + 1))
    labels = np.load(scene_dir / "oracle" / "point_labels.npy")
    assert labels.dtype == np.int32 and labels.shape == (CFG.n_points,)
    assert set(np.unique(labels).tolist()) <= set(range(0, 11)) and (labels > 0).mean() > 0.3
    # each point's colour is the pixel it was sampled from in its observing image
    imgs = {v + 1: np.asarray(Image.open(scene_dir / "images" / f"frame_{v + 1:05d}.png")) for v in range(CFG.n_views)}
    for pid in ids[::37]:
        p = rec.points3D[pid]
        (el,) = p.track.elements
        xy = rec.images[el.image_id].points2D[el.point2D_idx].xy
        np.testing.assert_array_equal(p.color, imgs[el.image_id][int(xy[1]), int(xy[0])])


def test_points_project_onto_their_label(scene_dir: Path) -> None:
    """Project every sparse point into every view (K, w2c as read back); where it is visible, compare ids."""
    rec = pycolmap.Reconstruction(str(scene_dir / "sparse" / "0"))
    xyz = np.stack([rec.points3D[i].xyz for i in sorted(rec.points3D.keys())])  # [P, 3]
    labels = np.load(scene_dir / "oracle" / "point_labels.npy")
    scene = build_scene(CFG.objects)
    match = total = 0
    for im in rec.images.values():
        K = rec.cameras[im.camera_id].calibration_matrix()
        w2c = np.eye(4)
        w2c[:3] = im.cam_from_world().matrix()
        _, _, depth = render_view(scene, SynthCamera(K=K, w2c=w2c, width=CFG.width, height=CFG.height))
        ids = _read_ids(scene_dir / "oracle" / "masks" / f"{Path(im.name).stem}.png")
        pc = xyz @ w2c[:3, :3].T + w2c[:3, 3]
        z = pc[:, 2]
        uv = pc[:, :2] / np.maximum(z, 1e-9)[:, None] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        j, i = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        inb = (z > 0) & (j >= 0) & (j < CFG.width) & (i >= 0) & (i < CFG.height)
        vis = np.zeros(len(xyz), bool)
        vis[inb] = np.abs(depth[i[inb], j[inb]] - z[inb]) < 2e-3 * z[inb]
        match += int((ids[i[vis], j[vis]] == labels[vis]).sum())
        total += int(vis.sum())
    frac = match / total
    print(f"point labels: {frac:.4f} of {total} visible (point, view) pairs land on their own oracle id")
    assert total > 5 * CFG.n_points and frac > 0.97


def test_deterministic_bytes(tmp_path: Path) -> None:
    cfg = SynthConfig(n_views=5, width=48, height=36, n_points=300, eval_frames=(2, 4), seed=3, point_noise=0.002)
    a, b, d = tmp_path / "a", tmp_path / "b", tmp_path / "d"
    write_lerf_scene(a, cfg)
    write_scene(b, cfg)
    write_lerf_scene(d, cfg, workers=3)  # views ray-cast by 3 forked processes: the same bytes
    fa = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    for other in (b, d):
        fb = sorted(p.relative_to(other) for p in other.rglob("*") if p.is_file())
        assert fa == fb and len(fa) > 20
        for rel in fa:
            assert (a / rel).read_bytes() == (other / rel).read_bytes(), (other.name, rel)
    c = tmp_path / "c"
    write_lerf_scene(c, SynthConfig(n_views=5, width=48, height=36, n_points=300, eval_frames=(2, 4), seed=4))
    assert (a / "images" / "frame_00001.png").read_bytes() != (c / "images" / "frame_00001.png").read_bytes()


def test_atomic_write(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = SynthConfig(n_views=4, width=32, height=24, n_points=50, eval_frames=(2,))
    out = tmp_path / "scene"

    def boom(*a: object, **k: object) -> None:
        raise RuntimeError("disk full")

    monkeypatch.setattr(lerf_mod, "write_jpg", boom)  # fails mid-write, after some images went out
    with pytest.raises(RuntimeError, match="disk full"):
        write_lerf_scene(out, cfg)
    assert list(tmp_path.iterdir()) == []  # neither out_dir nor a temporary sibling is left
    monkeypatch.undo()
    write_lerf_scene(out, cfg)
    (out / "marker").write_text("old")
    monkeypatch.setattr(lerf_mod, "write_jpg", boom)
    with pytest.raises(RuntimeError):
        write_lerf_scene(out, cfg)
    assert (out / "marker").read_text() == "old"  # a failed rewrite keeps the previous scene intact
    monkeypatch.undo()
    write_lerf_scene(out, cfg)
    assert not (out / "marker").exists() and (out / "sparse" / "0" / "points3D.bin").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["scene"]


@pytest.mark.parametrize("field,value", [
    ("n_views", 1), ("width", 4), ("height", 0), ("n_points", 0), ("fov_x_deg", 179.0), ("seed", -1),
    ("eval_frames", (0,)), ("eval_frames", (25,)), ("eval_frames", (3, 3)), ("eval_frames", [3]),
    ("objects", "room"), ("objects", "kitchen"), ("kind", "blender"), ("point_noise", -0.1),
    ("object_point_frac", 1.5), ("elevation_deg", (50.0, 10.0)), ("n_views", 2.5), ("width", True),
    ("jpeg_quality", 0), ("radius", float("nan")),
])
def test_config_validation_names_the_field(field: str, value: object) -> None:
    cfg = SynthConfig(**{field: value})  # type: ignore[arg-type]
    with pytest.raises(ParamError, match=f"'{field}'"):
        cfg.validate()
    with pytest.raises(ParamError):
        write_lerf_scene(Path("/nonexistent/never/written"), cfg)


def test_default_label_frames() -> None:
    assert SynthConfig().label_frames() == (5, 13, 21)
    assert SynthConfig(n_views=2).label_frames() == (1, 2)
    assert SynthConfig(eval_frames=(7,)).label_frames() == (7,)
    for n in range(2, 60):
        fr = SynthConfig(n_views=n).validate().label_frames()
        assert 1 <= min(fr) and max(fr) <= n


def test_presets_validate() -> None:
    SynthConfig().validate()
    SynthConfig.lerf_large().validate()
    SynthConfig.scannet_small().validate()
    with pytest.raises(ParamError, match="'kind'"):
        write_lerf_scene(Path("/nonexistent/x"), SynthConfig.scannet_small())


def test_lerf_sized_view_renders() -> None:
    """One 988x731 view of the 12-object preset (the whole LERF-sized scene is a script, not a test)."""
    cfg = SynthConfig.lerf_large()
    scene = build_scene(cfg.objects)
    rgb, ids, depth = render_view(scene, lerf_cameras(cfg)[40])
    assert rgb.shape == (731, 988, 3) and ids.shape == (731, 988)
    assert len(np.unique(ids)) >= 10 and (depth > 0).mean() > 0.9
