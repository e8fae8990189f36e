"""LERF-OVS label JSONs (labelme-style) -> typed ground truth, rasterised exactly as LangSplat does.

Format (reference/langsplat_protocol.md §3.1): {"info": {"name", "width", "height"}, "objects": [{"category": str,
"bbox": [x1,y1,x2,y2] or [[x1,y1],[x2,y2]], "segmentation": [[x,y], ...]}]}; other keys (LERF-OVS's `group`,
`depth`, `note`, ...) are ignored. Polygon points (ints or floats) are truncated to int32
and filled with cv2.fillPoly (value 1, edges included); objects sharing a category are OR-merged and their boxes
stacked. Malformed fields raise InputError naming the file and field; geometric oddities (zero-area polygon,
polygon leaving the image) are warnings so one bad polygon does not sink a frame.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.core.errors import InputError
from pipeline.core.progress import log

_INT32_LIMIT = 2**31 - 1


@dataclass(frozen=True, eq=False)
class CategoryGT:
    """All annotations of one query text in one frame: the OR of its polygons and every bbox (x1<=x2, y1<=y2)."""

    category: str
    mask: np.ndarray   # bool [H, W]
    boxes: np.ndarray  # float64 [k, 4] x_min, y_min, x_max, y_max (inclusive pixel coordinates)


@dataclass(frozen=True, eq=False)
class FrameLabels:
    """One annotated frame. `categories` keeps first-appearance order (LangSplat's positives order)."""

    frame_name: str               # info.name, e.g. "frame_00041.jpg"
    stem: str                     # Path(info.name).stem, e.g. "frame_00041": matches images/<stem>.*
    width: int
    height: int
    categories: list[CategoryGT]
    source: str = ""              # the JSON path, for messages

    @property
    def category_names(self) -> list[str]:
        return [c.category for c in self.categories]

    def get(self, category: str) -> CategoryGT:
        for c in self.categories:
            if c.category == category:
                return c
        raise KeyError(f"{self.source or self.frame_name}: no category {category!r}")


@dataclass(frozen=True)
class LabelWarning:
    """A recoverable problem in a label file; str() is one line naming the file and the field."""

    source: str
    field: str
    message: str

    def __str__(self) -> str:
        return f"{self.source}: {self.field}: {self.message}"


# ---------------------------------------------------------------------------------------------- parsing helpers

def _is_number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _fail(src: str, fld: str, msg: str) -> InputError:
    return InputError(f"{src}: {fld}: {msg}")


def _parse_info(data: dict, src: str) -> tuple[str, int, int]:
    info = data.get("info")
    if not isinstance(info, dict):
        raise _fail(src, "info", "expected an object with name, width, height")
    name = info.get("name")
    if not isinstance(name, str) or not name:
        raise _fail(src, "info.name", f"expected a non-empty string, got {name!r}")
    dims = []
    for key in ("width", "height"):
        v = info.get(key)
        if not isinstance(v, int) or isinstance(v, bool):
            raise _fail(src, f"info.{key}", f"expected an integer, got {v!r}")
        if v <= 0:
            raise _fail(src, f"info.{key}", f"expected a positive integer, got {v}")
        dims.append(v)
    return name, dims[0], dims[1]


def _parse_bbox(obj: dict, src: str, fld: str) -> np.ndarray:
    if "bbox" not in obj:
        raise _fail(src, fld, "missing")
    raw = obj["bbox"]
    flat: list[object] = []
    if isinstance(raw, list):
        for v in raw:
            flat.extend(v if isinstance(v, list) else [v])
    if len(flat) != 4 or not all(_is_number(v) for v in flat):
        raise _fail(src, fld, f"expected [x1, y1, x2, y2] or [[x1, y1], [x2, y2]] numbers, got {raw!r}"[:200])
    if not all(math.isfinite(float(v)) for v in flat):  # type: ignore[arg-type]
        raise _fail(src, fld, "coordinates must be finite")
    x1, y1, x2, y2 = (float(v) for v in flat)  # type: ignore[arg-type]
    # LangSplat applies min/max at scoring time; doing it here makes corner order irrelevant everywhere.
    return np.array([min(x1, x2), min(y1, y2), max(x1, x2), max(y1, y2)], dtype=np.float64)


def _parse_polygon(obj: dict, src: str, fld: str) -> np.ndarray:
    raw = obj.get("segmentation")
    bad = _fail(src, fld, "expected a list of [x, y] pairs")
    if not isinstance(raw, list) or not raw:
        raise bad
    for p in raw:
        if not (isinstance(p, list) and len(p) == 2 and _is_number(p[0]) and _is_number(p[1])):
            raise bad
        if not (math.isfinite(float(p[0])) and math.isfinite(float(p[1]))):
            raise _fail(src, fld, "coordinates must be finite")
        if abs(p[0]) >= _INT32_LIMIT or abs(p[1]) >= _INT32_LIMIT:
            raise _fail(src, fld, "coordinate outside the int32 range")
    return np.asarray(raw, dtype=np.int32)  # [n, 2] truncation toward zero, as LangSplat's polygon_to_mask


def polygon_area2(points: np.ndarray) -> int:
    """Twice the signed shoelace area of an int polygon [n, 2] (0 for < 3 points or collinear points)."""
    if len(points) < 3:
        return 0
    x = points[:, 0].astype(np.int64)
    y = points[:, 1].astype(np.int64)
    return int(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def rasterize_polygon(points: np.ndarray, height: int, width: int) -> np.ndarray:
    """LangSplat's polygon_to_mask: cv2.fillPoly value 1 on an (h, w) uint8 canvas -> bool [H, W]."""
    mask = np.zeros((height, width), dtype=np.uint8)
    cv2.fillPoly(mask, [np.ascontiguousarray(points, dtype=np.int32)], 1)
    return mask.astype(bool)


# ---------------------------------------------------------------------------------------------- public API

def parse_frame_labels(data: object, source: str) -> tuple[FrameLabels, list[LabelWarning]]:
    """Validate one decoded label JSON and rasterise it. `source` names the file in messages."""
    src = source
    if not isinstance(data, dict):
        raise _fail(src, "<root>", "expected a JSON object")
    name, width, height = _parse_info(data, src)
    objects = data.get("objects")
    if not isinstance(objects, list):
        raise _fail(src, "objects", "expected a list")
    warnings: list[LabelWarning] = []
    masks: dict[str, np.ndarray] = {}      # insertion order = first appearance
    boxes: dict[str, list[np.ndarray]] = {}
    for i, obj in enumerate(objects):
        base = f"objects[{i}]"
        if not isinstance(obj, dict):
            raise _fail(src, base, "expected an object")
        cat = obj.get("category")
        if not isinstance(cat, str):
            raise _fail(src, f"{base}.category", f"expected a string, got {type(cat).__name__}")
        if not cat.strip():
            raise _fail(src, f"{base}.category", "empty string")
        box = _parse_bbox(obj, src, f"{base}.bbox")
        pts = _parse_polygon(obj, src, f"{base}.segmentation")
        if cat not in masks:
            masks[cat] = np.zeros((height, width), dtype=bool)
            boxes[cat] = []
        boxes[cat].append(box)
        fld = f"{base}.segmentation"
        if polygon_area2(pts) == 0:
            warnings.append(LabelWarning(src, fld, f"zero-area polygon of {cat!r} skipped"))
            continue
        inside = ((pts[:, 0] >= 0) & (pts[:, 0] < width) & (pts[:, 1] >= 0) & (pts[:, 1] < height))
        poly = rasterize_polygon(pts, height, width)
        if not inside.all():
            what = "outside the image, skipped" if not poly.any() else "leaves the image, clipped"
            warnings.append(LabelWarning(src, fld, f"polygon of {cat!r} {what} ({width}x{height})"))
        masks[cat] |= poly
    cats = []
    for cat, m in masks.items():
        if not m.any():
            warnings.append(LabelWarning(src, "objects", f"category {cat!r} has an empty mask (still scored)"))
        cats.append(CategoryGT(cat, m, np.stack(boxes[cat]).reshape(-1, 4)))
    stem = Path(name).stem
    src_stem = Path(src).stem
    if src and src_stem and src_stem != stem and src.endswith(".json"):
        warnings.append(LabelWarning(src, "info.name", f"{name!r} does not match the file name"))
    return FrameLabels(name, stem, width, height, cats, source=src), warnings


def load_frame_labels(path: str | Path) -> tuple[FrameLabels, list[LabelWarning]]:
    """Read and parse one label JSON file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise InputError(f"{p}: cannot read: {e.strerror or e}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"{p}: <root>: not valid JSON (line {e.lineno}: {e.msg})") from None
    return parse_frame_labels(data, str(p))


def load_label_dir(folder: str | Path, pattern: str = "*.json",
                   log_warnings: bool = True) -> tuple[list[FrameLabels], list[LabelWarning]]:
    """Every label file under `folder` (sub-folders too), sorted by relative path (LangSplat's glob + sort).

    Every `*.json` is read, whatever its name (the README promises `label/*.json`; LERF-OVS names them
    frame_*.json, users do not): a JSON that is not a label file is an error naming it, never skipped silently.
    Warnings are also logged."""
    root = Path(folder)
    if not root.is_dir():
        raise InputError(f"{root}: label folder not found")
    frames: list[FrameLabels] = []
    warnings: list[LabelWarning] = []
    for p in sorted((q for q in root.rglob(pattern) if q.is_file()), key=lambda q: q.relative_to(root).as_posix()):
        fr, w = load_frame_labels(p)
        frames.append(fr)
        warnings.extend(w)
    if log_warnings:
        for w in warnings:
            log(f"warning: {w}")
    return frames, warnings


_SAFE = re.compile(r"[^A-Za-z0-9._-]")


def sanitize_category(name: str, max_len: int = 64) -> str:
    """A file-name-safe, collision-free stand-in for a category ("../../x" -> "_.._x-<hash>").

    Only [A-Za-z0-9._-], no leading dot (so never "." / ".." / hidden), at most max_len chars before the suffix.
    Any change (or an upper-case letter, so "Cup"/"cup" stay apart on case-insensitive file systems) appends
    "-" + 8 hex chars of sha1(name), so two different categories never map to the same name.
    """
    safe = _SAFE.sub("_", name).lstrip(".")[:max_len]
    if safe == name and name.lower() == name and safe:
        return safe
    digest = hashlib.sha1(name.encode("utf-8")).hexdigest()[:8]
    return f"{safe or 'category'}-{digest}"


def check_label_size(fr: FrameLabels, view_hw: tuple[int, int]) -> bool:
    """Refuse a label whose aspect ratio is not the views' (it would be rendered stretched), naming the file.

    A label may be at another resolution than the imported views (LERF-OVS labels are at the native image size,
    views may be downscaled): its frame is rendered at the label's size with the intrinsics scaled per axis. A
    1-pixel rounding is tolerated at either resolution (LERF-OVS has 988x730 labels on 988x731 frames; a
    downscale floors each side), anything more is a real aspect mismatch. -> whether a rounding was tolerated."""
    Hv, Wv = view_hw
    Hl, Wl = fr.height, fr.width
    sx, sy = Wl / Wv, Hl / Hv
    if abs(Hl - sx * Hv) <= max(1.0, sx) or abs(Wl - sy * Wv) <= max(1.0, sy):
        return sx != sy
    raise InputError(f"{fr.source or fr.frame_name}: info.width/info.height: the label is {Wl}x{Hl} but the views "
                     f"are {Wv}x{Hv}, a different aspect ratio (it would be rendered stretched); label the images at "
                     "their own size")


def match_label_files(label_dir: Path, names: list[str], known: set[str] | None = None,
                      view_hw: tuple[int, int] | None = None) -> list[tuple[FrameLabels, int]]:
    """(label, view index) of the label files whose frame is among the views `names`; the others are reported by
    name and skipped.

    known: the scene's object names (oracle/objects.json) when it has them; a category outside it is reported
    (it is still evaluated: with a real text encoder any text can be queried). view_hw: the imported views' size;
    a label of another aspect ratio is refused (check_label_size).
    """
    if not label_dir.is_dir():
        return []
    frames, _ = load_label_dir(label_dir)
    # a label names its frame by file name; views in sub-folders (images/cam0/0001.jpg) are matched by their path
    # without suffix, and by the bare stem only where no two views share it
    stems: dict[str, int] = {}
    for i, n in enumerate(names):
        stems[Path(n).with_suffix("").as_posix()] = i
    bare = [Path(n).stem for n in names]
    for i, b in enumerate(bare):
        if bare.count(b) == 1:
            stems.setdefault(b, i)
    out, rounded = [], []
    for fr in frames:
        for c in fr.categories if known is not None else ():
            if c.category not in known:
                log(f"warning: {fr.source or fr.frame_name}: category {c.category!r} is not an object of the scene "
                    "(oracle/objects.json); evaluated anyway")
        key = Path(fr.frame_name).with_suffix("").as_posix()
        if key not in stems:
            log(f"warning: {fr.source or fr.frame_name}: frame {key!r} is not among the imported views; skipped")
            continue
        if not fr.categories:
            log(f"warning: {fr.source or fr.frame_name}: no usable object; skipped")
            continue
        if view_hw is not None and check_label_size(fr, view_hw):
            rounded.append(fr.source or fr.frame_name)
        out.append((fr, stems[key]))
    if rounded:
        log(f"warning: {len(rounded)} label file(s) ({Path(rounded[0]).name}, ...) differ from the views' aspect by "
            f"a 1-pixel rounding ({out[0][0].width}x{out[0][0].height} on {view_hw[1]}x{view_hw[0]} views); "
            "accepted, rendered at the label's size")
    sizes = {(f.width, f.height) for f, _ in out}
    if len(sizes) > 1:
        raise InputError(f"{label_dir}: label frames have different sizes {sorted(sizes)}; LERF-OVS frames share one")
    return out
