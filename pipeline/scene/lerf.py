"""Typed cameras and views, and reading a scene in LERF-OVS layout (images/ + sparse/0 COLMAP model).

Distorted camera models are undistorted with pycolmap into a cached copy (pipeline/scene/undistort.py) when the scene
has no labels; with labels they are refused, since undistortion crops the images and would shift the polygons.
Cameras of different sizes are handled by resizing every image to the size of the first view (sorted by name) and
scaling that view's intrinsics per axis, which keeps the projection exact.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from pipeline.core.errors import InputError, ParamError
from pipeline.core.progress import Progress, log
from pipeline.scene.undistort import distorted_cameras, log_report, refuse_with_labels, undistort_scene

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".JPG", ".JPEG", ".PNG")
PASS_THROUGH_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")


@dataclass(frozen=True)
class ImportConfig:
    """`import` namespace of params.yaml."""

    downscale: int = 1  # integer factor (LangSplat's -r); applied before max_side
    max_side: int = 0  # 0 = keep; else the longer side is resized to at most this
    holdout_every: int = 0  # 0 = every view trains (LERF-OVS protocol); N = every Nth view held out for eval
    kind: str = "auto"  # auto | lerf | scannet (detected from the layout)
    frame_skip: int = 20  # ScanNet: take every Nth colour frame
    min_views: int = 2
    undistort: str = "auto"  # auto: distorted cameras are undistorted with pycolmap (scenes without labels); off

    def validate(self) -> None:
        if self.downscale < 1:
            raise ParamError("downscale: must be >= 1")
        if self.max_side < 0:
            raise ParamError("max_side: must be >= 0")
        if self.holdout_every < 0 or self.holdout_every == 1:
            raise ParamError("holdout_every: must be 0 (no holdout) or >= 2")
        if self.kind not in ("auto", "lerf", "scannet"):
            raise ParamError("kind: expected auto, lerf or scannet")
        if self.frame_skip < 1:
            raise ParamError("frame_skip: must be >= 1")
        if self.undistort not in ("auto", "off"):
            raise ParamError("undistort: expected auto or off")


@dataclass
class Views:
    """Everything downstream stages know about the cameras and the sparse points (the `views.zarr` contents)."""

    names: list[str]  # [V] image file names, sorted
    images: np.ndarray  # [V, H, W, 3] uint8 RGB
    K: np.ndarray  # [V, 3, 3] float32
    w2c: np.ndarray  # [V, 4, 4] float32, world-to-camera, OpenCV axes
    train: np.ndarray  # [V] bool
    eval: np.ndarray  # [V] bool
    points_xyz: np.ndarray  # [P, 3] float32
    points_rgb: np.ndarray  # [P, 3] uint8
    point_labels: np.ndarray | None = None  # [P] int32 ground-truth label per point (0 = unlabelled)
    kind: str = "lerf"

    @property
    def height(self) -> int:
        return int(self.images.shape[1])

    @property
    def width(self) -> int:
        return int(self.images.shape[2])

    def __post_init__(self) -> None:
        V = len(self.names)
        assert self.images.shape[0] == V and self.K.shape == (V, 3, 3) and self.w2c.shape == (V, 4, 4)


def target_size(w: int, h: int, cfg: ImportConfig) -> tuple[int, int]:
    w, h = w // cfg.downscale if cfg.downscale > 1 else w, h // cfg.downscale if cfg.downscale > 1 else h
    if cfg.max_side and max(w, h) > cfg.max_side:
        s = cfg.max_side / max(w, h)
        w, h = max(1, int(round(w * s))), max(1, int(round(h * s)))
    return w, h


def scale_K(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics of an image resized by (sx, sy) (pixel-corner origin, as COLMAP and gsplat use)."""
    S = np.diag([sx, sy, 1.0])
    return (S @ K).astype(np.float32)


def load_rgb(path: Path, size: tuple[int, int] | None = None) -> np.ndarray:
    """Read an 8-bit RGB image (RGBA: alpha dropped); anything else is a clear error naming the file."""
    try:
        with Image.open(path) as im:
            im.load()
            mode = im.mode
            if mode == "RGBA":
                im = im.convert("RGB")
            elif mode != "RGB":
                raise InputError(f"{path}: image mode is {mode} ({'16-bit' if mode.startswith('I') else 'not RGB'}); "
                                 "expected 8-bit RGB")
            if size is not None and im.size != size:
                im = im.resize(size, Image.BILINEAR)
            return np.asarray(im, dtype=np.uint8).copy()
    except InputError:
        raise
    except FileNotFoundError:
        raise InputError(f"{path}: image not found") from None
    except Exception as e:  # truncated / not an image
        raise InputError(f"{path}: unreadable image ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None


def detect_kind(scene_dir: Path) -> str:
    if (scene_dir / "sparse").is_dir() or (scene_dir / "images").is_dir():
        return "lerf"
    if (scene_dir / "color").is_dir() or (scene_dir / "transforms_train.json").is_file():
        return "scannet"
    raise InputError(f"{scene_dir}: neither a LERF-OVS layout (images/ + sparse/0/) nor a ScanNet layout "
                     "(color/ + pose/ or transforms_train.json)")


_CAMERA_PARAMS = (3, 4, 4, 5, 8, 8, 12, 5, 4, 5, 12, 16)  # COLMAP camera model id -> number of parameters


def _walk_bin(path: Path, record) -> None:
    """Walk a COLMAP .bin file's records without parsing their values: a count or length that runs past the end
    of the file is one line naming it (pycolmap would allocate from a garbage count: std::bad_alloc after minutes).
    `record(buf, off) -> next off` reads one record's fixed part and skips its variable part."""
    buf = path.read_bytes()
    if len(buf) < 8:
        raise InputError(f"{path}: truncated ({len(buf)} bytes, not even the record count)")
    (n,) = struct.unpack_from("<Q", buf, 0)
    off = 8
    for i in range(n):
        try:
            off = record(buf, off)
        except (struct.error, IndexError, ValueError):
            off = len(buf) + 1
        if off > len(buf):
            raise InputError(f"{path}: truncated or corrupt: the header counts {n} records but the file "
                             f"({len(buf)} bytes) ends inside record {i}")


def _camera_rec(buf: bytes, off: int) -> int:
    _, model, _, _ = struct.unpack_from("<iiQQ", buf, off)
    if not 0 <= model < len(_CAMERA_PARAMS):
        raise ValueError(model)
    return off + 24 + 8 * _CAMERA_PARAMS[model]


def _image_rec(buf: bytes, off: int) -> int:
    end = buf.index(b"\0", off + 64)  # id, qvec, tvec, camera id; then the NUL-terminated name
    (n2d,) = struct.unpack_from("<Q", buf, end + 1)
    return end + 9 + 24 * n2d


def _point_rec(buf: bytes, off: int) -> int:
    (track,) = struct.unpack_from("<Q", buf, off + 43)  # id, xyz, rgb, error, then the track length
    return off + 51 + 8 * track


def check_text_image_names(path: Path) -> None:
    """COLMAP's text reader takes the image name as the 10th space-separated token, so a name with a space is
    cut there ("IMG 0001.jpg" -> "IMG"). Detect it: more tokens than an image line has."""
    lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    i = 0
    while i < len(lines):
        line = lines[i].strip()
        i += 1
        if not line or line.startswith("#"):
            continue
        tok = line.split()
        if len(tok) > 10:
            name = line.split(None, 9)[9]
            raise InputError(f"{path}: line {i}: image {tok[0]} is named {name!r}, which contains a space; COLMAP's "
                             f"text format cuts it to {tok[9]!r}. Use the binary model (colmap model_converter "
                             "--output_type BIN) or rename the image")
        i += 1  # the image's POINTS2D line (may be empty), as COLMAP reads it


def check_colmap_files(sparse_dir: Path) -> None:
    """Checks pycolmap does not make cheaply: .bin sizes against their header counts, cut text names."""
    for stem, rec in (("cameras", _camera_rec), ("images", _image_rec), ("points3D", _point_rec)):
        if (sparse_dir / f"{stem}.bin").is_file():
            _walk_bin(sparse_dir / f"{stem}.bin", rec)
    if (sparse_dir / "images.txt").is_file() and not (sparse_dir / "images.bin").is_file():
        check_text_image_names(sparse_dir / "images.txt")


def check_unique_names(rec, sparse_dir: Path) -> None:
    """Two images of one name would be paired with one file on disk and one of the poses: refuse."""
    seen: dict[str, int] = {}
    for iid in sorted(rec.images):
        name = rec.images[iid].name
        if name in seen:
            raise InputError(f"{sparse_dir}: images {seen[name]} and {iid} are both named {name!r}; image names "
                             "must be unique")
        seen[name] = iid


def check_images_on_disk(images: list, img_dir: Path) -> None:
    """Every image the model names exists under images/ (before anything is read or undistorted)."""
    missing = [im for im in images if not (img_dir / im.name).is_file()]
    if missing:
        im = missing[0]
        more = f"; {len(missing)} of {len(images)} missing" if len(missing) > 1 else ""
        raise InputError(f"{img_dir / im.name}: image named in the COLMAP model (image {im.image_id}) is missing on "
                         f"disk{more}")


def read_colmap(sparse_dir: Path):
    """Read a COLMAP model (.bin or .txt, 3- or 5-file) with pycolmap; bad files are clear errors."""
    import pycolmap

    if not sparse_dir.is_dir():
        raise InputError(f"{sparse_dir}: COLMAP model folder not found (expected sparse/0/ with cameras, images, "
                         "points3D as .bin or .txt)")
    names = {p.name for p in sparse_dir.iterdir()}
    for stem in ("cameras", "images", "points3D"):
        if f"{stem}.bin" not in names and f"{stem}.txt" not in names:
            raise InputError(f"{sparse_dir}: {stem}.bin / {stem}.txt missing")
    check_colmap_files(sparse_dir)
    try:
        rec = pycolmap.Reconstruction(str(sparse_dir))
    except Exception as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise InputError(f"{sparse_dir}: unreadable COLMAP model ({msg[:200]})") from None
    check_unique_names(rec, sparse_dir)
    return rec


def _cam_from_world(im) -> np.ndarray:
    cfw = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
    w2c = np.eye(4)
    w2c[:3] = cfw.matrix()
    return w2c


def import_lerf_scene(scene_dir: Path, cfg: ImportConfig, cache_dir: Path | None = None) -> Views:
    """Read images/ and sparse/0 into `Views` (images sorted by name, optional resize, split).

    Distorted cameras are undistorted into `cache_dir` (the stage passes data/artifacts/<scene>/undistorted)
    when `cfg.undistort` is auto and the scene has no labels; without a cache_dir they are an error."""
    img_dir = scene_dir / "images"
    if not img_dir.is_dir():
        raise InputError(f"{img_dir}: images folder not found")
    sparse_dir = scene_dir / "sparse" / "0"
    rec = read_colmap(sparse_dir)
    images = sorted(rec.images.values(), key=lambda im: im.name)
    if not images:
        raise InputError(f"{scene_dir / 'sparse' / '0'}: the model has no images")
    if len(images) < cfg.min_views:
        raise InputError(f"{scene_dir / 'sparse' / '0'}: the model has {len(images)} image(s), need at least "
                         f"{cfg.min_views}")
    check_images_on_disk(images, img_dir)
    models = distorted_cameras(rec)
    if models:  # undistorted into a cached copy (pipeline/scene/undistort.py), which is then imported as is
        cid, model = sorted(models.items())[0]
        label_dir = scene_dir / "label"
        if label_dir.is_dir() and any(label_dir.rglob("*.json")):
            raise refuse_with_labels(sparse_dir, label_dir, models)
        if cfg.undistort == "off" or cache_dir is None:
            raise InputError(f"{sparse_dir}: camera {cid} uses the distorted model {model}; set "
                             "import.undistort: auto, or undistort first (colmap image_undistorter or "
                             "pycolmap.undistort_images) to get PINHOLE cameras")
        und = undistort_scene(rec, sparse_dir, img_dir, cache_dir)
        log_report(und)
        img_dir = und.image_dir
        rec = read_colmap(und.sparse_dir)
        images = sorted(rec.images.values(), key=lambda im: im.name)
    # validate cameras and poses first: nothing is read or written for a bad model
    Ks, w2cs, sizes = [], [], []
    for im in images:
        cam = rec.cameras[im.camera_id]
        if cam.model.name not in PASS_THROUGH_MODELS:  # only after a failed undistortion
            raise InputError(f"{sparse_dir}: camera {im.camera_id}: model {cam.model.name} after undistortion")
        if not getattr(im, "has_pose", True):
            raise InputError(f"{scene_dir / 'sparse' / '0'}: image {im.name} has no pose")
        w2c = _cam_from_world(im)
        if not np.isfinite(w2c).all():
            raise InputError(f"{scene_dir / 'sparse' / '0'}: image {im.name}: pose is not finite")
        K = np.asarray(cam.calibration_matrix(), dtype=np.float64)
        if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise InputError(f"{scene_dir / 'sparse' / '0'}: camera {im.camera_id}: invalid intrinsics")
        Ks.append(K)
        w2cs.append(w2c)
        sizes.append((int(cam.width), int(cam.height)))
    pts = sorted(rec.points3D.items())  # checked before any image is read, like the poses
    xyz = np.array([p.xyz for _, p in pts], np.float32).reshape(-1, 3)
    pts_rgb = np.array([p.color for _, p in pts], np.uint8).reshape(-1, 3)
    if not np.isfinite(xyz).all():
        raise InputError(f"{scene_dir / 'sparse' / '0'}: points3D has non-finite coordinates")
    W, H = target_size(*sizes[0], cfg)
    if len(set(sizes)) > 1:
        log(f"[import] cameras have {len(set(sizes))} different sizes; every image is resized to {W}x{H} "
            "(the first view's size) with its intrinsics scaled per axis")
    V = len(images)
    out = np.zeros((V, H, W, 3), np.uint8)
    K_out = np.zeros((V, 3, 3), np.float32)
    with Progress(V, "import images", unit="images") as prog:
        for i, im in enumerate(images):
            w0, h0 = sizes[i]
            rgb = load_rgb(img_dir / im.name, (W, H))
            with Image.open(img_dir / im.name) as probe:
                if probe.size != (w0, h0):
                    raise InputError(f"{img_dir / im.name}: image is {probe.size[0]}x{probe.size[1]} but its "
                                     f"COLMAP camera {im.camera_id} is {w0}x{h0}")
            out[i] = rgb
            K_out[i] = scale_K(Ks[i], W / w0, H / h0)
            prog.update(1)
    names = [im.name for im in images]
    train, ev = split(len(names), cfg)
    labels = None
    lab_path = scene_dir / "oracle" / "point_labels.npy"
    if lab_path.is_file():
        labels = np.load(lab_path, allow_pickle=False).astype(np.int32)
        if labels.shape != (len(xyz),):
            raise InputError(f"{lab_path}: has {labels.shape} labels but the model has {len(xyz)} points")
    return Views(names, out, K_out, np.stack(w2cs).astype(np.float32), train, ev, xyz, pts_rgb, labels, "lerf")


def split(V: int, cfg: ImportConfig) -> tuple[np.ndarray, np.ndarray]:
    """Train/eval masks: with holdout_every=N every Nth view is held out; else all train and eval = all views."""
    idx = np.arange(V)
    if cfg.holdout_every:
        ev = (idx % cfg.holdout_every) == 0
        return ~ev, ev
    return np.ones(V, bool), np.ones(V, bool)


def label_frames(scene_dir: Path) -> list[str]:
    """Stems of the annotated eval frames (label/*.json)."""
    d = scene_dir / "label"
    return sorted(p.stem for p in d.glob("*.json")) if d.is_dir() else []


def read_objects(scene_dir: Path) -> dict[int, str]:
    """oracle/objects.json -> {id: name}."""
    path = scene_dir / "oracle" / "objects.json"
    if not path.is_file():
        raise InputError(f"{path}: not found (the oracle backends need oracle/objects.json)")
    try:
        doc = json.loads(path.read_text())
        objs = doc["objects"]
        out = {}
        for i, o in enumerate(objs):
            if not isinstance(o.get("id"), int) or isinstance(o.get("id"), bool):
                raise InputError(f"{path}: objects[{i}].id: expected an integer")
            if not isinstance(o.get("name"), str):
                raise InputError(f"{path}: objects[{i}].name: expected text")
            out[o["id"]] = o["name"]
        return out
    except InputError:
        raise
    except (json.JSONDecodeError, KeyError, TypeError, AttributeError) as e:
        raise InputError(f"{path}: objects: malformed ({type(e).__name__}: {e})") from None
