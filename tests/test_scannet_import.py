"""ScanNet import on the synthetic room: both pose layouts give the cameras the generator rendered with, the frame
rule, mesh vertices/labels in file order, and bad scenes (inf poses, missing files, mismatched PLYs) are clear."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from pipeline.core.errors import InputError
from pipeline.scene.lerf import ImportConfig
from pipeline.scene.scannet import import_scannet_scene, read_ply_vertices, select_frames
from pipeline.synth import SynthCamera, SynthConfig, build_scene, render_view, write_scannet_scene
from pipeline.synth.io import read_ply, write_ply

SCENE = "synth0002_00"
CFG = SynthConfig.scannet_small()  # 200 frames 0..199 at 96x72


@pytest.fixture(scope="module")
def room(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("scannet") / SCENE
    write_scannet_scene(out, CFG)
    return out


@pytest.fixture(scope="module")
def raw(room: Path):
    return import_scannet_scene(room, ImportConfig())


@pytest.fixture(scope="module")
def blender(room: Path, tmp_path_factory: pytest.TempPathFactory):
    """The transforms_train.json layout: the same scene without pose/."""
    return import_scannet_scene(clone(room, tmp_path_factory.mktemp("tr"), drop=("pose",)), ImportConfig())


def clone(room: Path, tmp: Path, drop: tuple[str, ...] = ()) -> Path:
    out = tmp / SCENE
    shutil.copytree(room, out, ignore=lambda d, names: [n for n in names if Path(d) == room and n in drop])
    return out


def project(xyz: np.ndarray, K: np.ndarray, w2c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points [N, 3] -> (pixel coordinates [N, 2] with the pixel-corner origin, depth [N])."""
    pc = xyz.astype(np.float64) @ w2c[:3, :3].T.astype(np.float64) + w2c[:3, 3]  # [N, 3]
    z = pc[:, 2]
    uv = pc[:, :2] / np.maximum(z, 1e-9)[:, None] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    return uv, z


def test_frame_rule() -> None:
    assert select_frames(list(range(200)), 20) == (list(range(0, 200, 20)), None)
    assert select_frames(list(range(0, 200, 20)), 20) == (list(range(0, 200, 20)), None)  # OpenScene: keep all
    assert select_frames(list(range(0, 200, 20)), 40)[0] == list(range(0, 200, 40))
    assert select_frames(list(range(0, 200, 10)), 20)[0] == list(range(0, 200, 20))
    assert select_frames([5, 25, 45, 65], 40)[0] == [5, 45]  # counted from the first frame
    kept, note = select_frames(list(range(0, 100, 20)), 30)
    assert kept == list(range(0, 100, 20)) and "already at stride 20" in note
    kept, note = select_frames(list(range(0, 100, 20)), 1)
    assert kept == list(range(0, 100, 20)) and "keeping all 5" in note
    assert select_frames([0, 1, 2, 5, 40, 41], 20)[0] == [0, 40]  # gaps in a raw export


def test_raw_layout_frames_points_labels(room: Path, raw) -> None:
    assert raw.kind == "scannet"
    assert raw.names == [f"{i}.jpg" for i in range(0, 200, 20)]  # frame_skip 20 by frame number
    assert raw.images.shape == (10, 72, 96, 3) and raw.images.dtype == np.uint8
    np.testing.assert_array_equal(raw.images[3], np.asarray(Image.open(room / "color" / "60.jpg")))
    assert raw.K.dtype == np.float32 and raw.w2c.dtype == np.float32 and raw.train.all() and raw.eval.all()
    v, _ = read_ply(room / f"{SCENE}_vh_clean_2.ply")
    vl, _ = read_ply(room / f"{SCENE}_vh_clean_2.labels.ply")
    np.testing.assert_array_equal(raw.points_xyz, np.stack([v["x"], v["y"], v["z"]], 1))  # file order
    np.testing.assert_array_equal(raw.points_rgb, np.stack([v["red"], v["green"], v["blue"]], 1))
    assert raw.points_xyz.dtype == np.float32 and raw.points_rgb.dtype == np.uint8
    assert raw.point_labels.dtype == np.int32
    np.testing.assert_array_equal(raw.point_labels, vl["label"].astype(np.int32))
    assert set(np.unique(raw.point_labels).tolist()) == {0, 1, 2, 4, 5, 7, 8}
    fifty = import_scannet_scene(room, ImportConfig(frame_skip=50, holdout_every=2))
    assert fifty.names == ["0.jpg", "50.jpg", "100.jpg", "150.jpg"] and fifty.eval.tolist() == [1, 0, 1, 0]


def test_both_layouts_give_the_same_cameras(raw, blender) -> None:
    assert blender.names == [f"{i}.jpg" for i in range(200)]  # listed frames, numeric order, no frame_skip
    idx = [blender.names.index(n) for n in raw.names]
    np.testing.assert_allclose(blender.w2c[idx], raw.w2c, atol=1e-5)
    np.testing.assert_allclose(blender.K[idx], raw.K, atol=1e-5)
    np.testing.assert_array_equal(blender.images[idx], raw.images)
    np.testing.assert_array_equal(blender.points_xyz, raw.points_xyz)
    np.testing.assert_array_equal(blender.point_labels, raw.point_labels)
    K = np.array([[CFG.fx, 0, 48], [0, CFG.fx, 36], [0, 0, 1]])
    np.testing.assert_allclose(raw.K, np.broadcast_to(K, raw.K.shape), atol=1e-4)


def test_transforms_intrinsics_from_camera_angle_x(room: Path, raw, tmp_path: Path) -> None:
    s = clone(room, tmp_path, drop=("pose",))
    _edit_json(s, lambda d: [d.pop(k) for k in ("fl_x", "fl_y", "cx", "cy", "w", "h")] and None)
    v = import_scannet_scene(s, ImportConfig())
    np.testing.assert_allclose(v.K[::20], raw.K, atol=1e-4)


def test_vertices_project_onto_their_object_in_both_layouts(room: Path, raw, blender) -> None:
    """The convention round trip: a mesh vertex lands on the same pixel from both layouts, and that pixel of the
    generator's oracle mask holds the vertex's object; re-rendering from the imported camera gives the mask."""
    oid = np.load(room / "oracle" / "point_labels.npy")
    scene = build_scene("room")
    match = total = 0
    for name in ("0.jpg", "60.jpg", "140.jpg"):
        i, j = raw.names.index(name), blender.names.index(name)
        uv, z = project(raw.points_xyz, raw.K[i], raw.w2c[i])
        uv_b, z_b = project(blender.points_xyz, blender.K[j], blender.w2c[j])
        np.testing.assert_allclose(uv_b[z > 0.05], uv[z > 0.05], atol=1e-3)
        mask = np.asarray(Image.open(room / "oracle" / "masks" / f"{Path(name).stem}.png")).astype(np.int64)
        _, ids, depth = render_view(scene, SynthCamera(K=raw.K[i].astype(np.float64), w2c=raw.w2c[i].astype(np.float64),
                                                       width=raw.width, height=raw.height))
        assert (ids == mask).mean() > 0.999
        c, r = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        inb = (z > 0.05) & (c >= 0) & (c < raw.width) & (r >= 0) & (r < raw.height)
        vis = np.zeros(len(z), bool)
        vis[inb] = np.abs(depth[r[inb], c[inb]] - z[inb]) < 0.01 * z[inb]
        match += int((mask[r[vis], c[vis]] == oid[vis]).sum())
        total += int(vis.sum())
    print(f"visible (vertex, frame) pairs on their own object: {match / total:.4f} of {total}")
    assert total > 300 and match / total > 0.95, (match, total)


def test_downscale_and_resized_colour_frames(room: Path, raw, tmp_path: Path) -> None:
    half = import_scannet_scene(room, ImportConfig(downscale=2))
    assert half.images.shape == (10, 36, 48, 3)
    np.testing.assert_allclose(half.K[:, :2], raw.K[:, :2] / 2, atol=1e-5)
    # images resized after export (OpenScene's 320x240 case): intrinsic_color.txt still describes the full size
    s = clone(room, tmp_path)
    for p in (s / "color").glob("*.jpg"):
        Image.open(p).resize((48, 36), Image.BILINEAR).save(p)
    small = import_scannet_scene(s, ImportConfig())
    assert small.images.shape == (10, 36, 48, 3)
    np.testing.assert_allclose(small.K, half.K, atol=1e-5)
    (s / "intrinsic" / "intrinsic_color.txt").write_text("60 0 5 0\n0 60 30 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(InputError, match=r"intrinsic_color\.txt: principal point \(5, 30\) fits neither"):
        import_scannet_scene(s, ImportConfig())


def test_w2c_is_the_inverse_of_the_pose_file(room: Path, raw) -> None:
    for i, name in enumerate(raw.names):
        c2w = np.loadtxt(room / "pose" / f"{Path(name).stem}.txt")
        np.testing.assert_array_equal(raw.w2c[i], np.linalg.inv(c2w).astype(np.float32))


def test_stride_20_folder_keeps_all_frames(tmp_path: Path) -> None:
    s = tmp_path / "scene0001_00"
    write_scannet_scene(s, SynthConfig.scannet_small(n_views=5, n_points=1500, width=32, height=24, frame_stride=20))
    assert import_scannet_scene(s, ImportConfig()).names == ["0.jpg", "20.jpg", "40.jpg", "60.jpg", "80.jpg"]
    assert import_scannet_scene(s, ImportConfig(frame_skip=40)).names == ["0.jpg", "40.jpg", "80.jpg"]


def test_inf_poses_are_skipped_with_one_warning(room: Path, tmp_path: Path, capsys) -> None:
    s = clone(room, tmp_path)
    for n, bad in ((40, "inf"), (60, "-inf"), (80, "nan")):
        rows = (s / "pose" / f"{n}.txt").read_text().splitlines()
        rows[0] = " ".join([bad] * 4)
        (s / "pose" / f"{n}.txt").write_text("\n".join(rows) + "\n")
    capsys.readouterr()
    v = import_scannet_scene(s, ImportConfig())
    err = [ln for ln in capsys.readouterr().err.splitlines() if "non-finite" in ln]
    assert err == ["[import] skipped 3 frames with non-finite poses: 40, 60, 80"]
    assert v.names == [f"{i}.jpg" for i in (0, 20, 100, 120, 140, 160, 180)] and np.isfinite(v.w2c).all()
    with pytest.raises(InputError, match=r"pose: 7 usable frame\(s\) of 10 .* need at least 8"):
        import_scannet_scene(s, ImportConfig(min_views=8))


def test_inf_poses_in_transforms_json(room: Path, tmp_path: Path, capsys) -> None:
    s = clone(room, tmp_path, drop=("pose",))
    doc = json.loads((s / "transforms_train.json").read_text())
    for n in (3, 4, 63):
        doc["frames"][n]["transform_matrix"][1][3] = math.nan if n == 4 else math.inf
    (s / "transforms_train.json").write_text(json.dumps(doc))  # writes Infinity / NaN, as OpenGaussian's files have
    capsys.readouterr()
    v = import_scannet_scene(s, ImportConfig())
    err = [ln for ln in capsys.readouterr().err.splitlines() if "non-finite" in ln]
    assert err == ["[import] skipped 3 frames with non-finite poses: 3, 4, 63"]
    assert len(v.names) == 197 and "63.jpg" not in v.names and "62.jpg" in v.names
    doc["frames"] = doc["frames"][:2]
    doc["frames"][1]["transform_matrix"][0][0] = math.inf
    (s / "transforms_train.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match=r"transforms_train\.json: 1 usable frame\(s\) of 2"):
        import_scannet_scene(s, ImportConfig())


def _truncate_labels(s: Path) -> None:
    vl, _ = read_ply(s / f"{SCENE}_vh_clean_2.labels.ply")
    n = len(vl["x"]) - 5
    arr = np.empty(n, dtype=[(k, a.dtype) for k, a in vl.items()])
    for k, a in vl.items():
        arr[k] = a[:n]
    write_ply(s / f"{SCENE}_vh_clean_2.labels.ply", arr)


def _edit_json(s: Path, fn) -> None:
    doc = json.loads((s / "transforms_train.json").read_text())
    fn(doc)
    (s / "transforms_train.json").write_text(json.dumps(doc))


@pytest.mark.parametrize("drop, break_it, msg", [
    ((), _truncate_labels,
     rf"{SCENE}_vh_clean_2\.labels\.ply: has \d+ vertices but {SCENE}_vh_clean_2\.ply has \d+"),
    ((), lambda s: (s / f"{SCENE}_vh_clean_2.ply").unlink(), r"mesh not found \(expected <scene>_vh_clean_2\.ply"),
    ((), lambda s: (s / "intrinsic" / "intrinsic_color.txt").unlink(),
     r"intrinsic/intrinsic_color\.txt: colour intrinsics .*not found"),
    ((), lambda s: (s / "pose" / "20.txt").unlink(), r"pose/20\.txt: pose of colour frame 20\.jpg not found"),
    ((), lambda s: (s / "pose" / "40.txt").write_text("1 0 0\n0 1 0\n"), r"pose/40\.txt: .*expected a 4x4 matrix"),
    ((), lambda s: (s / "pose" / "40.txt").write_text("2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"),
     r"pose/40\.txt: not a rigid camera-to-world pose"),
    ((), lambda s: (s / "color" / "60.jpg").write_bytes(b"\xff\xd8 not a jpeg"), r"color/60\.jpg: unreadable image"),
    ((), lambda s: (s / f"{SCENE}_vh_clean_2.ply").write_bytes((s / f"{SCENE}_vh_clean_2.ply").read_bytes()[:900]),
     r"_vh_clean_2\.ply: PLY is truncated"),
    (("pose",), lambda s: _edit_json(s, lambda d: [d.pop("fl_x"), d.pop("camera_angle_x")]),
     r"transforms_train\.json: frames\[0\]: fl_x: missing"),
    (("pose",), lambda s: _edit_json(s, lambda d: d["frames"][7].update(file_path="color/missing")),
     r"transforms_train\.json: frames\[7\]\.file_path: 'color/missing' not found"),
    (("pose",), lambda s: _edit_json(s, lambda d: d["frames"][2].update(transform_matrix=[[1, 2]])),
     r"frames\[2\]\.transform_matrix: expected a 4x4"),
    (("pose",), lambda s: (s / "transforms_train.json").unlink(), r"no ScanNet poses"),
])
def test_bad_scenes(room: Path, tmp_path: Path, drop, break_it, msg) -> None:
    s = clone(room, tmp_path, drop=drop)
    break_it(s)
    with pytest.raises(InputError, match=msg):
        import_scannet_scene(s, ImportConfig())


def test_missing_labels_ply_gives_no_labels(room: Path, tmp_path: Path, capsys) -> None:
    s = clone(room, tmp_path, drop=(f"{SCENE}_vh_clean_2.labels.ply",))
    v = import_scannet_scene(s, ImportConfig())
    assert v.point_labels is None and len(v.points_xyz) > 1000
    assert f"{SCENE}_vh_clean_2.labels.ply not found" in capsys.readouterr().err


def test_ply_reader_ascii_and_big_endian_match_binary(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    n = 7
    dt = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("alpha", "u1"),
          ("label", "<u2")]
    v = np.empty(n, dtype=dt)
    for k in ("x", "y", "z"):
        v[k] = rng.normal(size=n).astype(np.float32)
    for k in ("red", "green", "blue", "alpha"):
        v[k] = rng.integers(0, 256, n)
    v["label"] = rng.integers(0, 41, n)
    write_ply(tmp_path / "b.ply", v, np.array([[0, 1, 2], [2, 3, 4]]))
    ref = read_ply_vertices(tmp_path / "b.ply")
    types = {"x": "float", "y": "float", "z": "float", "label": "ushort"}
    header = ["ply", "format {}", "comment made by a test", f"element vertex {n}"]
    header += [f"property {types.get(k, 'uchar')} {k}" for k, _ in dt]
    header += ["element face 1", "property list uchar int vertex_indices", "end_header"]
    body = "".join(" ".join(repr(float(r[k])) if k in "xyz" else str(int(r[k])) for k, _ in dt) + "\n" for r in v)
    (tmp_path / "a.ply").write_text("\n".join(header).format("ascii") + "\n" + body + "3 0 1 2\n")
    be = v.astype([(k, t.replace("<", ">")) for k, t in dt])
    (tmp_path / "be.ply").write_bytes(("\n".join(header).format("binary_big_endian 1.0") + "\n").encode()
                                      + be.tobytes() + b"\x03" + np.array([0, 1, 2], ">i4").tobytes())
    for other in ("a.ply", "be.ply"):
        got = read_ply_vertices(tmp_path / other)
        assert list(got) == list(ref)
        for k in ref:
            assert got[k].dtype == ref[k].dtype, (other, k)
            np.testing.assert_array_equal(got[k], ref[k])
    np.testing.assert_array_equal(ref["label"], v["label"])
    (tmp_path / "bad.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1\n2\n")
    with pytest.raises(InputError, match=r"bad\.ply: PLY is truncated \(2 of 3 vertex lines\)"):
        read_ply_vertices(tmp_path / "bad.ply")


def test_import_stage_writes_views(room: Path, tmp_path: Path) -> None:
    """The `import` stage on a ScanNet-layout scene named like a params.yaml scene."""
    from pipeline.core.context import make_context
    from stages import import_scene

    root = tmp_path / "root"
    (root / "data" / "scenes").mkdir(parents=True)
    shutil.copytree(room, root / "data" / "scenes" / "demo")
    params = Path(__file__).resolve().parents[1] / "params.yaml"
    ctx = make_context(import_scene.NAME, tuple(import_scene.NAMESPACES), "demo", "demo", params, root)
    import_scene.run(ctx)
    import zarr

    z = zarr.open_group(str(ctx.paths.store("views")), mode="r")
    assert z["w2c"].shape[1:] == (4, 4) and z["images"].shape[1:] == (72, 96, 3)
    assert z["point_labels"].shape == z["points_xyz"].shape[:1]
