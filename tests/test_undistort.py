"""Undistortion in import (issue 16 item 1): a scene rendered through a known radial distortion from an analytic
pinhole image, so the true undistorted image at the new intrinsics is known pixel for pixel."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from pipeline.core.errors import InputError
from pipeline.scene.lerf import ImportConfig, import_lerf_scene

W, H, F, K1 = 96, 72, 70.0, -0.18  # barrel distortion: the undistorted image is cropped


def pattern(u: np.ndarray, v: np.ndarray, view: int) -> np.ndarray:
    """A smooth RGB image as a function of pinhole pixel coordinates (pixel centres at +0.5) -> float [.., 3]."""
    return np.stack([0.5 + 0.4 * np.sin(u / 6.0 + view) * np.cos(v / 7.0),
                     0.5 + 0.4 * np.cos((u + v) / 9.0 - view),
                     0.5 + 0.35 * np.sin(v / 5.0 + 0.3 * u / 8.0)], -1)


def pixel_centres(w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    v, u = np.mgrid[0:h, 0:w].astype(np.float64) + 0.5  # [h, w] each
    return u, v


def make_distorted_scene(root: Path, n: int = 3, seed: int = 0) -> list[np.ndarray]:
    """SIMPLE_RADIAL views whose pixels are the analytic pinhole pattern seen through the distortion."""
    import pycolmap

    rng = np.random.default_rng(seed)
    (root / "images").mkdir(parents=True)
    (root / "sparse" / "0").mkdir(parents=True)
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=W, height=H, params=[F, W / 2, H / 2, K1], camera_id=1)
    rec.add_camera_with_trivial_rig(cam)
    u, v = pixel_centres(W, H)
    xy = cam.cam_from_img(np.stack([u.ravel(), v.ravel()], 1))  # [H*W, 2] undistorted normalised coordinates
    pu, pv = (F * xy[:, 0] + W / 2).reshape(H, W), (F * xy[:, 1] + H / 2).reshape(H, W)  # pinhole pixels
    w2cs = []
    for i in range(n):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        R, t = q * np.sign(np.linalg.det(q)), rng.normal(size=3)
        name = f"view_{i}.png"
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=i + 1),
                                         pycolmap.Rigid3d(pycolmap.Rotation3d(R), t))
        img = np.round(pattern(pu, pv, i) * 255).astype(np.uint8)  # [H, W, 3]
        Image.fromarray(img).save(root / "images" / name)
        w2c = np.eye(4)
        w2c[:3, :3], w2c[:3, 3] = R, t
        w2cs.append(w2c)
    for p in rng.normal(size=(5, 3)):
        rec.add_point3D(p, pycolmap.Track(), np.array([1, 2, 3], np.uint8))
    rec.write(str(root / "sparse" / "0"))
    return w2cs


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(10 * np.log10(1.0 / np.mean((a.astype(np.float64) - b) ** 2)))


def test_distorted_scene_is_undistorted_to_the_known_images(tmp_path, capsys):
    w2cs = make_distorted_scene(tmp_path / "s")
    cache = tmp_path / "artifacts" / "undistorted"
    v = import_lerf_scene(tmp_path / "s", ImportConfig(), cache)
    err = capsys.readouterr().err
    Hn, Wn = v.height, v.width
    assert (Wn, Hn) != (W, H)  # COLMAP keeps the valid pixels only: a crop (and rescale) happened
    K = v.K[0].astype(np.float64)
    assert K[0, 1] == 0 and abs(K[0, 0] - K[1, 1]) < 1e-3
    assert f"SIMPLE_RADIAL {W}x{H}" in err and f"-> PINHOLE {Wn}x{Hn} (fx {K[0, 0]:.2f}" in err and "keeps x" in err
    np.testing.assert_allclose(v.w2c, np.stack(w2cs), atol=1e-5)  # poses are untouched
    u, vv = pixel_centres(Wn, Hn)
    pu, pv = F * (u - K[0, 2]) / K[0, 0] + W / 2, F * (vv - K[1, 2]) / K[1, 1] + H / 2  # new pixel -> pinhole
    inner = (slice(1, -1), slice(1, -1))  # the outermost ring samples the border: left out
    for i in range(3):
        truth = pattern(pu, pv, i)  # [Hn, Wn, 3] the true undistorted image
        got = v.images[i] / 255.0
        assert psnr(got[inner], truth[inner]) > 38, psnr(got[inner], truth[inner])
        raw = np.asarray(Image.open(tmp_path / "s" / "images" / f"view_{i}.png").resize((Wn, Hn), Image.BILINEAR))
        assert psnr(raw[inner] / 255.0, truth[inner]) < 30  # the distorted input is far from it: the test can fail
    # the cached copy is reused for the same input and redone for a changed one
    (key,) = [p.name for p in cache.iterdir()]
    v2 = import_lerf_scene(tmp_path / "s", ImportConfig(), cache)
    assert "undistorted copy reused" in capsys.readouterr().err and np.array_equal(v2.images, v.images)
    img = np.asarray(Image.open(tmp_path / "s" / "images" / "view_1.png")).copy()
    img[0, 0] ^= 1
    Image.fromarray(img).save(tmp_path / "s" / "images" / "view_1.png")
    import_lerf_scene(tmp_path / "s", ImportConfig(), cache)
    assert "undistorted with pycolmap" in capsys.readouterr().err
    assert [p.name for p in cache.iterdir()] != [key] and len(list(cache.iterdir())) == 1


def test_distorted_scene_with_labels_or_undistort_off_is_refused(tmp_path):
    make_distorted_scene(tmp_path / "s", n=2)
    cache = tmp_path / "cache"
    with pytest.raises(InputError, match="distorted model SIMPLE_RADIAL; set import.undistort: auto"):
        import_lerf_scene(tmp_path / "s", ImportConfig(undistort="off"), cache)
    (tmp_path / "s" / "label").mkdir()
    (tmp_path / "s" / "label" / "view_0.json").write_text(json.dumps({"info": {}, "objects": []}))
    with pytest.raises(InputError, match=r"the scene has labels .*their polygons are in the distorted pixels"):
        import_lerf_scene(tmp_path / "s", ImportConfig(), cache)
    assert not cache.exists()  # nothing written


def test_import_command_undistorts_into_the_artifacts(tmp_path, capsys):
    """One command, no manual step: `opengaff import` on a distorted scene writes views.zarr from the cached copy."""
    import yaml

    from pipeline.cli import main
    from pipeline.core.schemas import VIEWS
    from pipeline.core.store import open_store

    root = tmp_path / "proj"
    make_distorted_scene(root / "data" / "scenes" / "mine", n=3)
    params = yaml.safe_load((Path(__file__).resolve().parents[1] / "params.yaml").read_text())
    params["scenes"] = {"mine": "own_oracle"}
    (root / "params.yaml").write_text(yaml.safe_dump(params))
    with pytest.raises(SystemExit) as e:
        main(["import", "mine", "--root", str(root), "--params", str(root / "params.yaml")])
    assert e.value.code == 0
    art = root / "data" / "artifacts" / "mine"
    (copy,) = list((art / "undistorted").iterdir())
    assert (copy / "sparse" / "cameras.bin").is_file() and len(list((copy / "images").iterdir())) == 3
    views = open_store(art / "views.zarr", VIEWS)
    assert views.sizes["W"] != W and np.allclose(views["K"][:, 0, 0], views["K"][:, 1, 1])
    assert "-> PINHOLE" in capsys.readouterr().err
