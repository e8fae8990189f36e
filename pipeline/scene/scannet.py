"""Reading a ScanNet-v2 scene for OpenGaussian's 3D protocol: posed colour frames, and the `_vh_clean_2` mesh whose
vertices (in file order) are the points, so that Gaussian i == mesh vertex i == GT label i (eval3d_protocol §2.4).

Two pose layouts; the raw one wins when both are present (it is what ScanNet ships, transforms_train.json is derived):
  (a) raw ScanNet / OpenScene export: color/<n>.jpg, pose/<n>.txt (4x4 camera-to-world, OpenCV axes),
      intrinsic/intrinsic_color.txt (4x4 or 3x3). Used when color/ and pose/ are both folders.
  (b) OpenGaussian's transforms_train.json (Blender/NeRF axes: camera y up, z backwards, i.e. c2w_opencv[:3, 1:3] =
      -c2w_blender[:3, 1:3]); fl_x/fl_y/cx/cy/w/h (top level, a frame may override them); file_path may lack the
      extension (.jpg, then .png is tried). Its frames are already subsampled: frame_skip is not applied.
Frames are ordered by frame number (the digits ending the file stem), names are the colour file names ("40.jpg").

Frame rule for (a): frame_skip counts frames of the original video. Let g be the stride of the folder (the gcd of the
gaps between frame numbers; 1 for a raw 0, 1, 2, ... export, 20 for OpenScene's 0, 20, 40, ...). When frame_skip is
a multiple of g, frames with (n - n_first) % frame_skip == 0 are kept (raw 0..N-1 with 20 -> 0, 20, 40, ...; an
OpenScene folder with 20 -> all of it; with 40 -> every other one). Otherwise the folder is already coarser than
asked (or at an incompatible stride) and every frame is kept, with a log line saying so.

Intrinsics: K is scaled per axis to the image size actually read (and then to downscale/max_side). In (a) the file
does not say which image size it describes; it is taken to describe the colour images when its principal point is
near their centre, else (images resized after export, e.g. OpenScene's 320x240 with the 1296x968 intrinsics) an image
of round(2 cx) x round(2 cy), logged. Frames whose pose has inf/NaN (ScanNet marks lost tracking that way;
OpenGaussian's scene0200_00 / scene0400_00 json has them) are skipped with one log line. w2c is the exact inverse of
the file's c2w. Layout (b) ignores transforms_test.json: the split comes from import.holdout_every as for LERF.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from pipeline.core.errors import InputError
from pipeline.core.progress import Progress, log
from pipeline.scene.axes import opencv_from_blender
from pipeline.scene.lerf import IMAGE_EXTS, ImportConfig, Views, load_rgb, scale_K, split, target_size
from pipeline.scene.ply import read_ply_vertices

MESH_GLOB = "*_vh_clean_2.ply"
_FRAME_NO = re.compile(r"(\d+)$")


@dataclass(frozen=True)
class Frame:
    """One colour frame before its pixels are read."""

    number: int  # frame number of the original video (sort key)
    image: Path
    c2w: np.ndarray  # [4, 4] float64, OpenCV axes (may be non-finite until filtered)
    K: np.ndarray  # [3, 3] float64 for an image of size K_size
    K_size: tuple[int, int]  # (w, h) the intrinsics describe
    size: tuple[int, int]  # (w, h) of the image file


# ---------------------------------------------------------------------------------------------------------- mesh


def find_mesh(scene_dir: Path) -> Path:
    """`<scene>_vh_clean_2.ply` (the folder's own name first, else the only match of the glob)."""
    own = scene_dir / f"{scene_dir.name}_vh_clean_2.ply"
    if own.is_file():
        return own
    found = sorted(scene_dir.glob(MESH_GLOB))
    if not found:
        raise InputError(f"{scene_dir}: mesh not found (expected <scene>_vh_clean_2.ply, e.g. {own.name})")
    if len(found) > 1:
        raise InputError(f"{scene_dir}: several meshes match {MESH_GLOB} ({', '.join(p.name for p in found)}); "
                         f"keep one or name it {own.name}")
    return found[0]


def read_mesh(scene_dir: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Mesh vertices in file order -> (xyz [P, 3] float32, rgb [P, 3] uint8, NYU40 labels [P] int32 or None)."""
    mesh = find_mesh(scene_dir)
    v = read_ply_vertices(mesh)
    for k in ("x", "y", "z", "red", "green", "blue"):
        if k not in v:
            raise InputError(f"{mesh}: vertex property {k!r} missing")
    xyz = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float32)  # [P, 3]
    if not np.isfinite(xyz).all():
        raise InputError(f"{mesh}: vertex x/y/z has non-finite values")
    rgb = np.stack([_as_int(v[c], mesh, c, 255) for c in ("red", "green", "blue")], 1).astype(np.uint8)  # [P, 3]
    lab_path = mesh.with_name(mesh.name[: -len(".ply")] + ".labels.ply")
    if not lab_path.is_file():
        log(f"[import] {lab_path.name} not found: no ground-truth point labels (3D evaluation needs them)")
        return xyz, rgb, None
    lv = read_ply_vertices(lab_path)
    if "label" not in lv:
        raise InputError(f"{lab_path}: vertex property 'label' missing")
    if len(lv["label"]) != len(xyz):
        raise InputError(f"{lab_path}: has {len(lv['label'])} vertices but {mesh.name} has {len(xyz)}; "
                         "they must be the same mesh")
    if all(k in lv for k in "xyz"):
        d = np.abs(np.stack([lv["x"], lv["y"], lv["z"]], 1).astype(np.float32) - xyz).max(initial=0.0)
        if not d <= 1e-4:
            log(f"[import] warning: {lab_path.name} vertices differ from {mesh.name} by up to {d:.3g}; labels are "
                "matched by vertex order")
    return xyz, rgb, _as_int(lv["label"], lab_path, "label", 2**31 - 1).astype(np.int32)


def _as_int(a: np.ndarray, path: Path, field: str, hi: int) -> np.ndarray:
    if not np.issubdtype(a.dtype, np.integer):
        raise InputError(f"{path}: vertex property {field!r} is {a.dtype}, expected an integer type")
    if len(a) and (int(a.min()) < 0 or int(a.max()) > hi):
        raise InputError(f"{path}: vertex property {field!r} has values outside 0..{hi}")
    return a


# -------------------------------------------------------------------------------------------------------- poses


def select_frames(numbers: list[int], frame_skip: int) -> tuple[list[int], str | None]:
    """Apply the frame rule of the module docstring to sorted frame numbers -> (kept, note for the log or None)."""
    if not numbers:
        return [], None
    n0 = numbers[0]
    g = 0
    for n in numbers[1:]:
        g = math.gcd(g, n - n0)
    g = max(g, 1)
    if frame_skip % g == 0:
        return [n for n in numbers if (n - n0) % frame_skip == 0], None
    return list(numbers), (f"colour frames are already at stride {g} ({', '.join(map(str, numbers[:3]))}, ...); "
                           f"frame_skip {frame_skip} is not a multiple of it, keeping all {len(numbers)}")


def _matrix(path: Path, what: str) -> np.ndarray:
    """A 4x4 (or 3x4 / 3x3) whitespace-separated matrix file; inf/nan parse (they are filtered later)."""
    if not path.is_file():
        raise InputError(f"{path}: {what} not found")
    try:
        rows = [[float(x) for x in ln.split()] for ln in path.read_text().splitlines() if ln.strip()]
        m = np.array(rows, dtype=np.float64)
    except (ValueError, UnicodeDecodeError):
        raise InputError(f"{path}: {what}: expected rows of numbers") from None
    if m.shape not in ((4, 4), (3, 4), (3, 3)):
        raise InputError(f"{path}: {what}: expected a 4x4 matrix, got shape {m.shape}")
    return m


def _pose(m: np.ndarray, where: str) -> np.ndarray:
    """Pad a 3x4 pose to 4x4 and check a finite pose is rigid (rotation + translation)."""
    m = np.asarray(m, dtype=np.float64)
    if m.shape == (3, 4):
        m = np.vstack([m, [0.0, 0.0, 0.0, 1.0]])
    if m.shape != (4, 4):
        raise InputError(f"{where}: expected a 4x4 camera-to-world matrix, got shape {m.shape}")
    if np.isfinite(m).all():
        R = m[:3, :3]
        if np.abs(m[3] - [0, 0, 0, 1]).max() > 1e-6 or np.abs(R @ R.T - np.eye(3)).max() > 1e-2 \
                or np.linalg.det(R) < 0:
            raise InputError(f"{where}: not a rigid camera-to-world pose (rotation + translation, last row 0 0 0 1)")
    return m


def _image_size(path: Path) -> tuple[int, int]:
    try:
        with Image.open(path) as im:
            return im.size
    except FileNotFoundError:
        raise InputError(f"{path}: image not found") from None
    except Exception as e:
        raise InputError(f"{path}: unreadable image ({type(e).__name__})") from None


def _intrinsics_size(K: np.ndarray, size: tuple[int, int], path: Path) -> tuple[int, int]:
    """Which image size the raw-layout colour intrinsics describe (see the module docstring)."""
    w, h = size
    rx, ry = 2 * K[0, 2] / w, 2 * K[1, 2] / h
    if abs(rx - 1) <= 0.2 and abs(ry - 1) <= 0.2:
        return size
    if rx > 1.2 and ry > 1.2 and abs(rx / ry - 1) <= 0.05:
        native = (int(round(2 * K[0, 2])), int(round(2 * K[1, 2])))
        log(f"[import] {path.name}: principal point ({K[0, 2]:g}, {K[1, 2]:g}) describes ~{native[0]}x{native[1]} "
            f"images but the colour frames are {w}x{h}; intrinsics scaled per axis")
        return native
    raise InputError(f"{path}: principal point ({K[0, 2]:g}, {K[1, 2]:g}) fits neither the {w}x{h} colour frames "
                     "nor a resized copy of them")


def raw_frames(scene_dir: Path, cfg: ImportConfig) -> list[Frame]:
    """Layout (a): color/ + pose/ + intrinsic/intrinsic_color.txt, frame rule applied."""
    color = scene_dir / "color"
    by_no: dict[int, Path] = {}
    for p in sorted(color.iterdir()):
        if p.suffix in IMAGE_EXTS and p.stem.isdigit():
            if int(p.stem) in by_no:
                raise InputError(f"{p}: a second colour image for frame {int(p.stem)} ({by_no[int(p.stem)].name})")
            by_no[int(p.stem)] = p
    if not by_no:
        raise InputError(f"{color}: no colour frames (expected <frame number>.jpg)")
    kept, note = select_frames(sorted(by_no), cfg.frame_skip)
    if note:
        log(f"[import] {color}: {note}")
    kpath = scene_dir / "intrinsic" / "intrinsic_color.txt"
    K = _matrix(kpath, "colour intrinsics (the raw ScanNet layout needs intrinsic/intrinsic_color.txt, 4x4)")[:3, :3]
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0 or K[0, 2] <= 0 or K[1, 2] <= 0:
        raise InputError(f"{kpath}: invalid intrinsics (fx, fy, cx, cy must be finite and > 0)")
    frames, K_sizes = [], {}
    for n in kept:
        ppath = scene_dir / "pose" / f"{n}.txt"
        c2w = _pose(_matrix(ppath, f"pose of colour frame {by_no[n].name}"), str(ppath))
        size = _image_size(by_no[n])
        if size not in K_sizes:
            K_sizes[size] = _intrinsics_size(K, size, kpath)
        frames.append(Frame(n, by_no[n], c2w, K, K_sizes[size], size))
    return frames


def transforms_frames(scene_dir: Path) -> list[Frame]:
    """Layout (b): transforms_train.json (Blender axes -> OpenCV), frames as listed, sorted by frame number."""
    path = scene_dir / "transforms_train.json"
    try:
        doc = json.loads(path.read_text())  # Infinity / NaN tokens parse (filtered later)
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: not valid JSON ({e.msg}, line {e.lineno})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("frames"), list) or not doc["frames"]:
        raise InputError(f"{path}: frames: expected a non-empty list")
    frames, seen = [], {}
    for i, fr in enumerate(doc["frames"]):
        where = f"{path}: frames[{i}]"
        if not isinstance(fr, dict) or not isinstance(fr.get("file_path"), str):
            raise InputError(f"{where}.file_path: expected text")
        img = _resolve_image(scene_dir, fr["file_path"])
        if img is None:
            raise InputError(f"{where}.file_path: {fr['file_path']!r} not found (tried as is, .jpg, .png)")
        m = _FRAME_NO.search(img.stem)
        if m is None:
            raise InputError(f"{where}.file_path: {fr['file_path']!r} has no frame number at the end of its name")
        n = int(m.group(1))
        if n in seen:
            raise InputError(f"{where}.file_path: frame {n} is listed twice (also frames[{seen[n]}])")
        seen[n] = i
        try:
            c2w = opencv_from_blender(_pose(np.array(fr["transform_matrix"], dtype=np.float64),
                                            f"{where}.transform_matrix"))
        except (KeyError, ValueError, TypeError):
            raise InputError(f"{where}.transform_matrix: expected a 4x4 list of numbers") from None
        size = _image_size(img)
        K, K_size = _json_intrinsics(doc, fr, size, where)
        frames.append(Frame(n, img, c2w, K, K_size, size))
    resized = sum(f.K_size != f.size for f in frames)
    if resized:
        log(f"[import] {path.name}: {resized} frame(s) have images of another size than their w/h; intrinsics "
            "scaled per axis")
    return sorted(frames, key=lambda f: f.number)


def _resolve_image(scene_dir: Path, file_path: str) -> Path | None:
    p = scene_dir / file_path
    if p.suffix in IMAGE_EXTS and p.is_file():
        return p
    for ext in (".jpg", ".png"):
        q = p.with_name(p.name + ext)
        if q.is_file():
            return q
    return None


def _json_intrinsics(doc: dict, fr: dict, size: tuple[int, int], where: str) -> tuple[np.ndarray, tuple[int, int]]:
    """fl_x/fl_y/cx/cy/w/h of the frame, else of the file; fl_x may come from camera_angle_x, w/h from the image."""

    def get(key: str) -> float | None:
        v = fr.get(key, doc.get(key))
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise InputError(f"{where}: {key}: expected a positive number, got {v!r}")
        return float(v)

    w, h = get("w") or size[0], get("h") or size[1]
    fx = get("fl_x")
    if fx is None:
        ang = get("camera_angle_x")
        if ang is None:
            raise InputError(f"{where}: fl_x: missing (and no camera_angle_x)")
        fx = 0.5 * w / math.tan(0.5 * ang)
    fy = get("fl_y") or fx
    cx, cy = get("cx") or w / 2, get("cy") or h / 2
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    return K, (int(round(w)), int(round(h)))


def _drop_nonfinite(frames: list[Frame]) -> list[Frame]:
    bad = [f.number for f in frames if not np.isfinite(f.c2w).all()]
    if bad:
        shown = ", ".join(map(str, bad[:30])) + (f", ... ({len(bad) - 30} more)" if len(bad) > 30 else "")
        log(f"[import] skipped {len(bad)} frame{'s' if len(bad) > 1 else ''} with non-finite poses: {shown}")
    return [f for f in frames if np.isfinite(f.c2w).all()]


# ------------------------------------------------------------------------------------------------------- import


def scannet_frames(scene_dir: Path, cfg: ImportConfig) -> tuple[list[Frame], Path]:
    """The usable frames of either layout (raw preferred) and the file/folder their poses came from."""
    if (scene_dir / "color").is_dir() and (scene_dir / "pose").is_dir():
        src, frames = scene_dir / "pose", raw_frames(scene_dir, cfg)
    elif (scene_dir / "transforms_train.json").is_file():
        src, frames = scene_dir / "transforms_train.json", transforms_frames(scene_dir)
    else:
        raise InputError(f"{scene_dir}: no ScanNet poses (expected color/ + pose/ + intrinsic/, or "
                         "transforms_train.json)")
    n_all = len(frames)
    frames = _drop_nonfinite(frames)
    if len(frames) < cfg.min_views:
        raise InputError(f"{src}: {len(frames)} usable frame(s) of {n_all} (non-finite poses skipped), need at "
                         f"least {cfg.min_views} (import.min_views)")
    return frames, src


def import_scannet_scene(scene_dir: Path, cfg: ImportConfig) -> Views:
    """Frames + mesh vertices/labels -> `Views` (kind "scannet"); everything is validated before pixels are read."""
    scene_dir = Path(scene_dir)
    frames, src = scannet_frames(scene_dir, cfg)
    names = [f.image.name for f in frames]
    if len(set(names)) != len(names):
        raise InputError(f"{src}: two frames share an image file name; names must be unique")
    xyz, rgb, labels = read_mesh(scene_dir)
    W, H = target_size(*frames[0].size, cfg)
    sizes = sorted({f.size for f in frames})
    if len(sizes) > 1:
        log(f"[import] colour frames have {len(sizes)} different sizes; every image is resized to {W}x{H} "
            "(the first frame's size) with its intrinsics scaled per axis")
    V = len(frames)
    images = np.zeros((V, H, W, 3), np.uint8)  # [V, H, W, 3]
    K_out = np.zeros((V, 3, 3), np.float32)
    w2c = np.zeros((V, 4, 4), np.float32)
    with Progress(V, "import images", unit="images") as prog:
        for i, f in enumerate(frames):
            images[i] = load_rgb(f.image, (W, H))
            K_out[i] = scale_K(f.K, W / f.K_size[0], H / f.K_size[1])
            w2c[i] = np.linalg.inv(f.c2w)  # exact inverse of the file's pose (rounded poses are not quite rigid)
            prog.update(1)
    train, ev = split(V, cfg)
    return Views(names, images, K_out, w2c, train, ev, xyz, rgb, labels, "scannet")
