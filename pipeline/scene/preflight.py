"""Pre-flight check of a scene before any stage runs (`opengaff check`, the graph's first stage per scene).

A user's scene used to fail one stage at a time: a missing SAM checkpoint surfaced only when `segment` started,
after import. This checks, one line each, what every stage will need: the layout, the camera models (pinhole,
undistorted automatically, or refused), the label files (readable, naming imported views, of the views' aspect),
and the masks/features backends (each backend's own check: SAM and OpenCLIP checkpoints present, or the oracle
files; pipeline/preprocess/segmentation.py and embedding.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pipeline.core.errors import OpenGaffError


@dataclass(frozen=True)
class Check:
    """One line of the report."""

    name: str
    ok: bool
    detail: str

    def __str__(self) -> str:
        return f"{'ok  ' if self.ok else 'FAIL'} {self.name}: {self.detail}"


def _run(name: str, fn) -> Check:
    try:
        return Check(name, True, fn())
    except OpenGaffError as e:
        return Check(name, False, str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__)


def _lerf_cameras(scene_dir: Path, imp) -> tuple[str, list[str], tuple[int, int] | None]:
    """-> (detail, image names, (H, W) of the first camera) of a LERF-layout scene's COLMAP model."""
    from pipeline.core.errors import InputError
    from pipeline.scene.lerf import check_images_on_disk, read_colmap
    from pipeline.scene.undistort import distorted_cameras

    sparse = scene_dir / "sparse" / "0"
    rec = read_colmap(sparse)
    images = sorted(rec.images.values(), key=lambda im: im.name)
    if not images:
        raise InputError(f"{sparse}: the model has no images")
    check_images_on_disk(images, scene_dir / "images")
    models = sorted({c.model.name for c in rec.cameras.values()})
    distorted = distorted_cameras(rec)
    has_labels = (scene_dir / "label").is_dir() and any((scene_dir / "label").rglob("*.json"))
    cam0 = rec.cameras[images[0].camera_id]
    detail = f"{len(images)} images, {len(rec.cameras)} camera(s) {', '.join(models)}"
    if distorted:
        if has_labels:
            from pipeline.scene.undistort import refuse_with_labels

            raise refuse_with_labels(sparse, scene_dir / "label", distorted)
        if imp.undistort == "off":
            raise InputError(f"{sparse}: distorted camera model(s) {', '.join(sorted(set(distorted.values())))} "
                             "and import.undistort: off")
        detail += " (distorted: import undistorts them with pycolmap)"
    return detail, [im.name for im in images], (int(cam0.height), int(cam0.width))


def _labels(scene_dir: Path, names: list[str], hw: tuple[int, int] | None) -> str:
    from pipeline.scene.labels import match_label_files

    d = scene_dir / "label"
    n_files = sum(1 for p in d.rglob("*.json") if p.is_file()) if d.is_dir() else 0
    if not n_files:
        return "no label/ files (nothing to score; the scene still trains and answers `opengaff ask`)"
    frames = match_label_files(d, names, None, hw)
    if not frames:
        from pipeline.core.errors import InputError

        raise InputError(f"{d}: none of the {n_files} label files names an imported view")
    pairs = sum(len(f.categories) for f, _ in frames)
    skipped = n_files - len(frames)
    return (f"{len(frames)} of {n_files} label files name imported views ({pairs} frame-category pairs)"
            + (f"; {skipped} skipped, named in the warnings above" if skipped else ""))


def preflight(scene_dir: Path, imp, seg, emb) -> list[Check]:
    """Every check, one Check each; a failing check does not stop the later ones (all problems at once).
    seg, emb: the segment / embed settings (SegmentConfig, EmbedConfig)."""
    from pipeline.preprocess.embedding import EMBED_BACKENDS
    from pipeline.preprocess.segmentation import SEGMENT_BACKENDS
    from pipeline.scene.lerf import detect_kind

    if not scene_dir.is_dir():
        return [Check("scene", False, f"{scene_dir}: scene folder not found")]
    kind = _run("layout", lambda: imp.kind if imp.kind != "auto" else detect_kind(scene_dir))
    out = [Check("layout", kind.ok, f"{kind.detail} ({scene_dir})" if kind.ok else kind.detail)]
    if not kind.ok:
        return out
    names: list[str] | None = None  # the views, where known before import (not in a ScanNet layout)
    hw = None
    if kind.detail == "lerf":
        info: dict = {}

        def cams() -> str:
            detail, info["names"], info["hw"] = _lerf_cameras(scene_dir, imp)
            return detail

        out.append(_run("cameras", cams))
        names, hw = info.get("names", []), info.get("hw")
        if out[-1].ok:
            out.append(_run("labels", lambda: _labels(scene_dir, names, hw)))
    else:
        out.append(Check("cameras", True, "ScanNet layout (pinhole intrinsics; checked by import)"))

    out.append(_run("masks", lambda: SEGMENT_BACKENDS[seg.backend].check(seg, scene_dir, names)))
    out.append(_run("features", lambda: EMBED_BACKENDS[emb.backend].check(emb, scene_dir)))
    return out
