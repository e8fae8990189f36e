"""ScanNet-layout writer: PLY files, poses vs transforms_train.json, intrinsics, oracle masks, frame naming."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from pipeline.core.errors import ParamError
from pipeline.synth import SynthConfig, build_scene, render_view, write_scannet_scene, write_scene
from pipeline.synth.io import read_ply
from pipeline.synth.render import SynthCamera

CFG = SynthConfig.scannet_small(n_views=60, n_points=8000)


@pytest.fixture(scope="module")
def room(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("scannet") / "synth0001_00"
    s = write_scannet_scene(out, CFG)
    assert s.kind == "scannet" and s.n_views == 60 and 0.7 * 8000 < s.n_points < 1.3 * 8000
    return out


def _ply_header(path: Path) -> list[str]:
    data = path.read_bytes()
    return data[: data.index(b"end_header\n")].decode("ascii").splitlines()


def _mat(path: Path) -> np.ndarray:
    return np.array([[float(x) for x in ln.split()] for ln in path.read_text().splitlines()])


def test_ply_files(room: Path) -> None:
    mesh, lab = room / "synth0001_00_vh_clean_2.ply", room / "synth0001_00_vh_clean_2.labels.ply"
    h = _ply_header(mesh)
    assert h[1] == "format binary_little_endian 1.0"
    assert [ln for ln in h if ln.startswith("property")][:6] == [
        "property float x", "property float y", "property float z",
        "property uchar red", "property uchar green", "property uchar blue"]
    assert "property ushort label" in _ply_header(lab)
    v, f = read_ply(mesh)
    vl, fl = read_ply(lab)
    g, gf = read_ply(room / "points3d.ply")
    n = len(v["x"])
    assert gf is None and len(g["x"]) == n == len(vl["x"])
    for k in ("x", "y", "z", "red", "green", "blue"):
        np.testing.assert_array_equal(v[k], vl[k])
        np.testing.assert_array_equal(v[k], g[k])
    assert f is not None and fl is not None and len(f) > n and f.min() >= 0 and f.max() < n
    np.testing.assert_array_equal(f, fl)
    # vertices stay inside the room and sit on surfaces with unit normals
    xyz = np.stack([v["x"], v["y"], v["z"]], 1)
    assert xyz.min() > -1e-3 and xyz[:, 0].max() < 5.001 and xyz[:, 1].max() < 4.001
    np.testing.assert_allclose(np.linalg.norm(np.stack([g["nx"], g["ny"], g["nz"]], 1), axis=1), 1.0, atol=1e-6)
    labels = vl["label"]
    assert labels.dtype == np.uint16
    assert set(np.unique(labels).tolist()) == {0, 1, 2, 4, 5, 7, 8}  # NYU40 + unannotated
    assert 0 < (labels == 0).mean() < 0.05
    # oracle ids per vertex agree with the NYU40 labels through objects.json names
    oid = np.load(room / "oracle" / "point_labels.npy")
    names = {o["id"]: o["name"] for o in json.loads((room / "oracle" / "objects.json").read_text())["objects"]}
    nyu = {"wall": 1, "floor": 2, "bed": 4, "chair": 5, "table": 7, "door": 8, "box": 0}
    assert oid.shape == (n,) and oid.dtype == np.int32
    np.testing.assert_array_equal(labels, [nyu[names[k]] for k in oid])


def test_poses_match_transforms(room: Path) -> None:
    tr = json.loads((room / "transforms_train.json").read_text())
    K = _mat(room / "intrinsic" / "intrinsic_color.txt")
    assert K.shape == (4, 4) and (tr["w"], tr["h"]) == (CFG.width, CFG.height)
    np.testing.assert_allclose([tr["fl_x"], tr["fl_y"], tr["cx"], tr["cy"]], [K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
                               atol=1e-6)
    np.testing.assert_allclose(tr["camera_angle_x"], 2 * np.arctan(tr["w"] / (2 * tr["fl_x"])))
    assert [fr["file_path"] for fr in tr["frames"]] == [f"color/{i}" for i in range(CFG.n_views)]
    for fr in tr["frames"]:
        stem = fr["file_path"].split("/")[1]
        c2w = _mat(room / "pose" / f"{stem}.txt")
        blender = np.array(fr["transform_matrix"])
        back = blender.copy()
        back[:3, 1:3] *= -1.0  # Blender (x right, y up, z back) -> OpenCV (x right, y down, z forward)
        np.testing.assert_allclose(back, c2w, atol=1e-9)
        R = c2w[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
        assert np.linalg.det(R) > 0 and (c2w[3] == [0, 0, 0, 1]).all()
        assert 0 < c2w[0, 3] < 5 and 0 < c2w[1, 3] < 4 and R[2, 2] < 0  # inside the room, looking down a bit


def test_files_reproduce_the_masks_and_vertices_project_on_their_id(room: Path) -> None:
    """Rebuilding cameras from pose/ + intrinsic/ re-renders oracle masks exactly; visible vertices hit their id."""
    K = _mat(room / "intrinsic" / "intrinsic_color.txt")[:3, :3]
    v, _ = read_ply(room / "synth0001_00_vh_clean_2.ply")
    xyz = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64)
    oid = np.load(room / "oracle" / "point_labels.npy")
    scene = build_scene("room")
    match = total = 0
    for stem in ("0", "17", "42"):
        w2c = np.linalg.inv(_mat(room / "pose" / f"{stem}.txt"))
        rgb, ids, depth = render_view(scene, SynthCamera(K=K, w2c=w2c, width=CFG.width, height=CFG.height))
        mask = np.asarray(Image.open(room / "oracle" / "masks" / f"{stem}.png")).astype(np.uint16)
        np.testing.assert_array_equal(mask, ids)
        jpg = np.asarray(Image.open(room / "color" / f"{stem}.jpg"))
        assert jpg.shape == rgb.shape and np.abs(jpg.astype(int) - rgb).mean() < 6
        pc = xyz @ w2c[:3, :3].T + w2c[:3, 3]
        z = pc[:, 2]
        uv = pc[:, :2] / np.maximum(z, 1e-9)[:, None] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        j, i = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        inb = (z > 0.05) & (j >= 0) & (j < CFG.width) & (i >= 0) & (i < CFG.height)
        vis = np.zeros(len(xyz), bool)
        vis[inb] = np.abs(depth[i[inb], j[inb]] - z[inb]) < 0.01 * z[inb]
        match += int((ids[i[vis], j[vis]] == oid[vis]).sum())
        total += int(vis.sum())
    print(f"scannet vertices: {match / total:.4f} of {total} visible (vertex, frame) pairs on their own id")
    assert total > 500 and match / total > 0.95


def test_frame_stride_and_layout(tmp_path: Path) -> None:
    cfg = SynthConfig.scannet_small(n_views=3, width=32, height=24, n_points=2000, frame_stride=20)
    out = tmp_path / "scene0000_00"
    write_scene(out, cfg)
    assert sorted(p.name for p in (out / "color").iterdir()) == ["0.jpg", "20.jpg", "40.jpg"]
    assert sorted(p.name for p in (out / "pose").iterdir()) == ["0.txt", "20.txt", "40.txt"]
    assert sorted(p.name for p in (out / "oracle" / "masks").iterdir()) == ["0.png", "20.png", "40.png"]
    assert (out / "scene0000_00_vh_clean_2.labels.ply").exists()
    # deterministic: a second write gives identical bytes
    out2 = tmp_path / "again" / "scene0000_00"
    write_scene(out2, cfg)
    for p in out.rglob("*"):
        if p.is_file():
            assert p.read_bytes() == (out2 / p.relative_to(out)).read_bytes(), p
    with pytest.raises(ParamError, match="'kind'"):
        write_scannet_scene(tmp_path / "x", SynthConfig())
    with pytest.raises(ParamError, match="'frame_stride'"):
        write_scannet_scene(tmp_path / "x", SynthConfig.scannet_small(frame_stride=0))
    assert not (tmp_path / "x").exists()
