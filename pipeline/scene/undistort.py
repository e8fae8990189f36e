"""Undistort a COLMAP scene with distorted cameras (SIMPLE_RADIAL, RADIAL, OPENCV, ...) into a cached copy.

The rasterizer models a pinhole camera only, so `import` (with `import.undistort: auto`) runs COLMAP's own
undistorter (pycolmap.undistort_images, as 3DGS's convert.py and nerfstudio do) into
`data/artifacts/<scene>/undistorted/<key>/` and imports that copy. The key is a hash of the model files and the
images, so a changed input is undistorted afresh and an unchanged one is reused. COLMAP keeps only the valid
(non-blank) pixels, which crops and rescales each image; the new size and intrinsics are reported per camera.
A scene with labels is refused: its polygons are in distorted pixels of the original images.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.core.errors import InputError
from pipeline.core.progress import log

PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")


@dataclass(frozen=True)
class Undistorted:
    """Where the undistorted copy lives and what changed per camera (one line each)."""

    image_dir: Path
    sparse_dir: Path
    report: list[str]
    reused: bool


def distorted_cameras(rec) -> dict[int, str]:
    """camera id -> model name of every camera the rasterizer cannot take as is."""
    return {cid: cam.model.name for cid, cam in rec.cameras.items() if cam.model.name not in PINHOLE_MODELS}


def _input_key(sparse_dir: Path, image_dir: Path, names: list[str]) -> str:
    """Content hash of the model files and the images it names (what the undistorted copy is computed from)."""
    h = hashlib.sha256(b"undistort-v1")
    for p in sorted(q for q in sparse_dir.iterdir() if q.is_file()):
        h.update(p.name.encode() + b"\0" + p.read_bytes())
    for n in sorted(names):
        h.update(n.encode("utf-8") + b"\0")
        with open(image_dir / n, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()[:16]


def crop_report(before, after) -> str:
    """One line: model, size and intrinsics before -> after, and the part of the original image kept (the new
    image's edge midpoints mapped into the original, distorted pixels)."""
    fx, fy, cx, cy = (float(v) for v in after.calibration_matrix()[[0, 1, 0, 1], [0, 1, 2, 2]])
    w, h = int(after.width), int(after.height)
    edges = np.array([[0.0, cy], [w, cy], [cx, 0.0], [cx, h]])  # [4, 2] left, right, top, bottom in new pixels
    rays = np.concatenate([(edges - [cx, cy]) / [fx, fy], np.ones((4, 1))], 1)  # [4, 3] camera-space rays
    orig = before.img_from_cam(rays)  # [4, 2] the same rays in the original, distorted pixels
    x0, x1, y0, y1 = orig[0, 0], orig[1, 0], orig[2, 1], orig[3, 1]
    params = ", ".join(f"{v:.6g}" for v in before.params)
    return (f"camera {before.camera_id}: {before.model.name} {before.width}x{before.height} ({params}) -> PINHOLE "
            f"{w}x{h} (fx {fx:.2f}, fy {fy:.2f}, cx {cx:.2f}, cy {cy:.2f}); keeps x {x0:.1f}..{x1:.1f}, "
            f"y {y0:.1f}..{y1:.1f} of the original")


def undistort_scene(rec, sparse_dir: Path, image_dir: Path, cache_root: Path) -> Undistorted:
    """Undistort every image of `rec` (read from sparse_dir) into cache_root/<key>/{images,sparse}, or reuse it.

    Written into a temporary sibling and renamed when complete, so a killed run leaves no half copy; copies of
    other keys (older inputs) are removed."""
    import pycolmap

    names = sorted(im.name for im in rec.images.values())
    key = _input_key(sparse_dir, image_dir, names)
    out = cache_root / key
    reused = (out / "sparse" / "cameras.bin").is_file()
    if not reused:
        cache_root.mkdir(parents=True, exist_ok=True)
        tmp = cache_root / f".tmp-{key}-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        level = pycolmap.logging.minloglevel
        try:
            pycolmap.logging.minloglevel = 1  # COLMAP's per-image INFO lines: our own report says what changed
            pycolmap.undistort_images(str(tmp), str(sparse_dir), str(image_dir), output_type="COLMAP")
            shutil.rmtree(tmp / "stereo", ignore_errors=True)  # MVS configs and scripts: not used here
            for f in tmp.glob("run-colmap-*.sh"):
                f.unlink()
            if not (tmp / "sparse" / "cameras.bin").is_file():
                raise InputError(f"{sparse_dir}: pycolmap.undistort_images wrote no model into {tmp}")
            os.replace(tmp, out)
        except InputError:
            raise
        except Exception as e:
            msg = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise InputError(f"{sparse_dir}: undistortion failed ({msg[:200]})") from None
        finally:
            pycolmap.logging.minloglevel = level
            shutil.rmtree(tmp, ignore_errors=True)
    for old in cache_root.iterdir():
        if old.name != key and not old.name.startswith(".tmp-"):
            shutil.rmtree(old, ignore_errors=True)
    new = pycolmap.Reconstruction(str(out / "sparse"))
    report = [crop_report(rec.cameras[cid], new.cameras[cid]) for cid in sorted(distorted_cameras(rec))]
    return Undistorted(out / "images", out / "sparse", report, reused)


def refuse_with_labels(sparse_dir: Path, label_dir: Path, models: dict[int, str]) -> InputError:
    cid, model = sorted(models.items())[0]
    return InputError(f"{sparse_dir}: camera {cid} uses the distorted model {model} and the scene has labels "
                      f"({label_dir}): their polygons are in the distorted pixels, which undistortion crops and "
                      "moves, so it is not done automatically; undistort the images (colmap image_undistorter) and "
                      "redraw the labels on the undistorted images")


def log_report(u: Undistorted) -> None:
    log(f"[import] distorted cameras {'(undistorted copy reused)' if u.reused else 'undistorted with pycolmap'} "
        f"-> {u.image_dir.parent}")
    for line in u.report:
        log(f"[import] {line}")
