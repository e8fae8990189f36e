"""Import round-trips: a pycolmap-written model -> views.zarr -> the same K and poses; bad scenes are clear errors."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from pipeline.core.errors import InputError
from pipeline.scene.lerf import ImportConfig, import_lerf_scene


def _rot(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def make_scene(root: Path, n=4, sizes=None, model="PINHOLE", text=False, seed=0, names=None) -> dict:
    """A tiny LERF-layout scene written with pycolmap; returns the ground truth. names: image names (default
    frame_00001.png, ...), sub-folders of images/ allowed."""
    import pycolmap

    rng = np.random.default_rng(seed)
    sizes = sizes or [(40, 30)] * n
    (root / "images").mkdir(parents=True)
    (root / "sparse" / "0").mkdir(parents=True)
    rec = pycolmap.Reconstruction()
    cams = {}
    gt = {"K": [], "w2c": [], "names": []}
    for i in range(n):
        w, h = sizes[i]
        if (w, h) not in cams:
            cid = len(cams) + 1
            params = [50.0 + cid, 52.0 + cid, w / 2 + 0.3, h / 2 - 0.2] if model == "PINHOLE" else [50.0, w / 2, h / 2, 0.01]
            cam = pycolmap.Camera(model=model, width=w, height=h, params=params, camera_id=cid)
            rec.add_camera_with_trivial_rig(cam)
            cams[(w, h)] = cid
        cid = cams[(w, h)]
        R, t = _rot(rng), rng.normal(size=3)
        name = names[i] if names else f"frame_{i + 1:05d}.png"
        (root / "images" / name).parent.mkdir(parents=True, exist_ok=True)
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=cid, image_id=i + 1),
                                         pycolmap.Rigid3d(pycolmap.Rotation3d(R), t))
        Image.fromarray(rng.integers(0, 255, (h, w, 3), dtype=np.uint8)).save(root / "images" / name)
        w2c = np.eye(4)
        w2c[:3, :3], w2c[:3, 3] = R, t
        gt["w2c"].append(w2c)
        gt["K"].append(rec.cameras[cid].calibration_matrix())
        gt["names"].append(name)
    pts = rng.normal(size=(7, 3))
    for p in pts:
        rec.add_point3D(p, pycolmap.Track(), np.array([10, 20, 30], np.uint8))
    if text:
        rec.write_text(str(root / "sparse" / "0"))
    else:
        rec.write(str(root / "sparse" / "0"))
    gt["points"] = pts
    return gt


@pytest.mark.parametrize("text", [False, True])
def test_roundtrip_K_and_poses(tmp_path, text):
    gt = make_scene(tmp_path / "s", text=text)
    v = import_lerf_scene(tmp_path / "s", ImportConfig())
    assert v.names == gt["names"]
    np.testing.assert_allclose(v.K, np.stack(gt["K"]), atol=1e-5)
    np.testing.assert_allclose(v.w2c, np.stack(gt["w2c"]), atol=1e-5)
    np.testing.assert_allclose(np.sort(v.points_xyz, 0), np.sort(gt["points"], 0), atol=1e-5)
    assert v.images.shape == (4, 30, 40, 3) and v.train.all() and v.eval.all()


def test_three_file_legacy_model(tmp_path):
    gt = make_scene(tmp_path / "s", text=True)
    for f in ("rigs.txt", "frames.txt"):
        (tmp_path / "s" / "sparse" / "0" / f).unlink()
    v = import_lerf_scene(tmp_path / "s", ImportConfig())
    np.testing.assert_allclose(v.w2c, np.stack(gt["w2c"]), atol=1e-5)


def test_downscale_scales_K(tmp_path):
    gt = make_scene(tmp_path / "s")
    v = import_lerf_scene(tmp_path / "s", ImportConfig(downscale=2))
    assert v.images.shape == (4, 15, 20, 3)
    np.testing.assert_allclose(v.K[:, :2], np.stack(gt["K"])[:, :2] / 2, atol=1e-5)


def test_cameras_of_different_sizes_are_resized(tmp_path):
    gt = make_scene(tmp_path / "s", sizes=[(40, 30), (40, 30), (80, 50), (40, 30)])
    v = import_lerf_scene(tmp_path / "s", ImportConfig())
    assert v.images.shape == (4, 30, 40, 3)
    np.testing.assert_allclose(v.K[2, 0], gt["K"][2][0] * 0.5, atol=1e-5)
    np.testing.assert_allclose(v.K[2, 1], gt["K"][2][1] * 30 / 50, atol=1e-5)


def test_holdout_split(tmp_path):
    make_scene(tmp_path / "s", n=5)
    v = import_lerf_scene(tmp_path / "s", ImportConfig(holdout_every=2))
    assert v.eval.tolist() == [True, False, True, False, True] and (v.train == ~v.eval).all()


@pytest.mark.parametrize("break_it, msg", [
    (lambda s: shutil.rmtree(s / "images"), r"images: images folder not found"),
    (lambda s: shutil.rmtree(s / "sparse"), r"sparse/0: COLMAP model folder not found"),
    (lambda s: (s / "images" / "frame_00002.png").unlink(), r"frame_00002\.png: image named in the COLMAP model"),
    (lambda s: (s / "images" / "frame_00003.png").write_bytes(b"\x89PNG\r\n\x1a\n trunc"), r"frame_00003\.png: unreadable image"),
    (lambda s: Image.new("I;16", (40, 30)).save(s / "images" / "frame_00001.png"), r"frame_00001\.png: image mode is I;16 \(16-bit\)"),
    (lambda s: Image.new("L", (40, 30)).save(s / "images" / "frame_00001.png"), r"frame_00001\.png: image mode is L \(not RGB\)"),
    (lambda s: (s / "sparse" / "0" / "images.bin").write_bytes((s / "sparse" / "0" / "images.bin").read_bytes()[:37]), r"sparse/0/images\.bin: truncated or corrupt"),
])
def test_bad_scenes(tmp_path, break_it, msg):
    make_scene(tmp_path / "s")
    break_it(tmp_path / "s")
    with pytest.raises(InputError, match=msg):
        import_lerf_scene(tmp_path / "s", ImportConfig())


def test_distorted_model_rejected(tmp_path):
    make_scene(tmp_path / "s", model="SIMPLE_RADIAL")
    with pytest.raises(InputError, match="distorted model SIMPLE_RADIAL; set import.undistort: auto, or undistort first"):
        import_lerf_scene(tmp_path / "s", ImportConfig())


def test_empty_model(tmp_path):
    import pycolmap

    (tmp_path / "s" / "images").mkdir(parents=True)
    (tmp_path / "s" / "sparse" / "0").mkdir(parents=True)
    pycolmap.Reconstruction().write(str(tmp_path / "s" / "sparse" / "0"))
    with pytest.raises(InputError, match="the model has no images"):
        import_lerf_scene(tmp_path / "s", ImportConfig())


def test_truncated_points3D_bin_fails_fast_naming_the_file(tmp_path):
    """issue 20 item 10: sizes are checked against the header counts before pycolmap allocates from them."""
    import time

    make_scene(tmp_path / "s")
    p = tmp_path / "s" / "sparse" / "0" / "points3D.bin"
    b = p.read_bytes()
    for cut in (len(b) - 1, 60, 9):
        p.write_bytes(b[:cut])
        t0 = time.perf_counter()
        with pytest.raises(InputError, match=r"points3D\.bin: truncated or corrupt: the header counts 7 records"):
            import_lerf_scene(tmp_path / "s", ImportConfig())
        assert time.perf_counter() - t0 < 5
    p.write_bytes(b[:8 + 43] + (b"\xff" * 8) + b[8 + 51:])  # a garbage track length in the first point
    with pytest.raises(InputError, match=r"points3D\.bin: truncated or corrupt"):
        import_lerf_scene(tmp_path / "s", ImportConfig())


def test_duplicate_image_names_are_refused(tmp_path):
    """issue 20 item 4: two images of one name would share one file and take one of two poses."""
    make_scene(tmp_path / "s", names=["a.png", "b.png", "a.png", "c.png"], text=True)
    with pytest.raises(InputError, match=r"sparse/0: images 1 and 3 are both named 'a\.png'"):
        import_lerf_scene(tmp_path / "s", ImportConfig())


def test_text_model_name_cut_at_a_space_is_named(tmp_path):
    """issue 16 item 2: COLMAP's text reader cuts "IMG 0002.png" to "IMG"; say so and point to the binary model."""
    names = ["IMG 0001.png", "IMG 0002.png", "x.png"]
    make_scene(tmp_path / "s", n=3, names=names, text=True)
    with pytest.raises(InputError, match=r"images\.txt: line \d+: image 1 is named 'IMG 0001\.png', which contains "
                                         r"a space; COLMAP's text format cuts it to 'IMG'\. Use the binary model"):
        import_lerf_scene(tmp_path / "s", ImportConfig())
    shutil.rmtree(tmp_path / "s")
    make_scene(tmp_path / "s", n=3, names=names)  # the binary model keeps the whole name
    assert import_lerf_scene(tmp_path / "s", ImportConfig()).names == names


@pytest.mark.parametrize("text", [False, True])
def test_unicode_and_sub_folder_names(tmp_path, text):
    names = ["cam0/0001.jpg", "cam0/0002.jpg", "cam1/0001.jpg", "café_ñ_日本.png"]
    gt = make_scene(tmp_path / "s", names=names, text=text)
    v = import_lerf_scene(tmp_path / "s", ImportConfig())
    assert v.names == sorted(names)
    order = [names.index(n) for n in v.names]
    np.testing.assert_allclose(v.w2c, np.stack(gt["w2c"])[order], atol=1e-5)
    for i, n in enumerate(v.names):  # each view got its own file's pixels
        np.testing.assert_array_equal(v.images[i], np.asarray(Image.open(tmp_path / "s" / "images" / n).convert("RGB")))
