"""LERF-OVS-layout scene writer: images/, sparse/0 (pycolmap 4), label/, oracle/, scene.json."""

from __future__ import annotations

import math
import multiprocessing
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from pipeline.core.errors import ParamError
from pipeline.core.progress import log, track
from pipeline.synth.config import SynthConfig, config_record
from pipeline.synth.geometry import SceneGeometry
from pipeline.synth.io import atomic_dir, write_jpg, write_json, write_png
from pipeline.synth.labels import frame_objects
from pipeline.synth.render import Hits, SynthCamera, cast, intrinsics, look_at, render_hits
from pipeline.synth.scenes import build_scene

TARGET = np.array([0.0, 0.0, 0.04])  # look-at point: just above the table centre


@dataclass(frozen=True)
class SynthSummary:
    """What a writer produced (counts for logs and tests)."""

    out_dir: Path
    kind: str
    n_views: int
    n_points: int
    n_objects: int
    n_label_frames: int
    n_label_objects: int  # LERF objects entries (connected components) over all label frames


def frame_name(index0: int) -> str:
    """0-based view index -> LERF image name, 1-based without gaps."""
    return f"frame_{index0 + 1:05d}.png"


def lerf_cameras(cfg: SynthConfig) -> list[SynthCamera]:
    """A jittered ring around the table: azimuth in order, elevation oscillating 3 times over the ring."""
    rng = np.random.default_rng([cfg.seed, 1])
    n = cfg.n_views
    e0, e1 = (math.radians(x) for x in cfg.elevation_deg)
    K = intrinsics(cfg.width, cfg.height, cfg.fx)
    cams = []
    for k in range(n):
        az = 2 * math.pi * (k + rng.uniform(-0.25, 0.25)) / n
        el = e0 + (e1 - e0) * (0.5 - 0.5 * math.cos(2 * math.pi * 3 * k / n))
        r = cfg.radius * (1.0 + rng.uniform(-0.08, 0.08))
        target = TARGET + np.array([rng.uniform(-0.04, 0.04), rng.uniform(-0.04, 0.04), 0.0])
        eye = target + r * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        cams.append(SynthCamera(K=K, w2c=look_at(eye, target), width=cfg.width, height=cfg.height))
    return cams


def point_budgets(n_points: int, n_views: int) -> list[int]:
    return [n_points // n_views + (1 if v < n_points % n_views else 0) for v in range(n_views)]


def sample_pixels(hits: Hits, ids: np.ndarray, budget: int, obj_frac: float, rng: np.random.Generator) -> np.ndarray:
    """Flat pixel indices (ascending) on visible surfaces: ~obj_frac of them on objects, the rest anywhere."""
    flat_hit = np.flatnonzero(hits.prim.reshape(-1) >= 0)
    if len(flat_hit) == 0 or budget == 0:
        return np.zeros(0, dtype=np.int64)
    flat_obj = np.flatnonzero(ids.reshape(-1) > 0)
    n_obj = min(int(round(budget * obj_frac)), len(flat_obj))
    pick_obj = rng.choice(flat_obj, size=n_obj, replace=False) if n_obj else np.zeros(0, np.int64)
    rest = np.setdiff1d(flat_hit, pick_obj, assume_unique=True)
    n_rest = budget - n_obj
    if n_rest <= len(rest):
        pick_rest = rng.choice(rest, size=n_rest, replace=False)
    else:  # a tiny image asked for more points than it has pixels: repeat pixels
        pick_rest = rng.choice(flat_hit, size=n_rest, replace=True)
    return np.sort(np.concatenate([pick_obj, pick_rest]).astype(np.int64))


def camera_model(cfg: SynthConfig) -> pycolmap.Camera:
    K = intrinsics(cfg.width, cfg.height, cfg.fx)
    cam = pycolmap.Camera.create_from_model_name(1, "PINHOLE", float(K[0, 0]), cfg.width, cfg.height)
    cam.params = [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]
    return cam


def objects_json(scene: SceneGeometry) -> dict:
    names = scene.all_names
    return {"objects": [{"id": k, "name": names[k]} for k in sorted(names)]}


_SCENE: SceneGeometry | None = None  # set in pool workers (forked from the parent, which set it)


def _cast_view(cam: SynthCamera) -> tuple[Hits, np.ndarray, np.ndarray]:
    hits = cast(_SCENE, cam)
    rgb, ids = render_hits(_SCENE, cam, hits)
    return hits, rgb, ids


def _rendered_views(scene: SceneGeometry, cams: list[SynthCamera], workers: int) -> Iterator[tuple]:
    """(hits, rgb, ids) per camera, in camera order. Ray casting is the slow part (seconds per LERF-sized view)
    and each view depends only on (scene, camera), so `workers` > 1 forked processes cast views in parallel;
    the seeded point sampling stays in the parent, in view order, so the scene is the same for any count."""
    global _SCENE
    _SCENE = scene
    if workers <= 1 or len(cams) < 2 or "fork" not in multiprocessing.get_all_start_methods():
        yield from map(_cast_view, cams)
        return
    with multiprocessing.get_context("fork").Pool(min(workers, len(cams))) as pool:
        yield from pool.imap(_cast_view, cams)


def write_lerf_scene(out_dir: Path, cfg: SynthConfig, workers: int = 1) -> SynthSummary:
    """Render and write a complete LERF-OVS-layout scene into out_dir (replaced atomically); `workers`
    processes ray-cast the views (the files are identical for any count)."""
    cfg.validate()
    if cfg.kind != "lerf":
        raise ParamError(f"synth config field 'kind': write_lerf_scene needs 'lerf', got {cfg.kind!r}")
    out_dir = Path(out_dir)
    scene = build_scene(cfg.objects, cfg.layout)
    cams = lerf_cameras(cfg)
    budgets = point_budgets(cfg.n_points, cfg.n_views)
    rng = np.random.default_rng([cfg.seed, 2])
    eval_set = set(cfg.label_frames())
    n_label_objects = 0
    with atomic_dir(out_dir) as tmp:
        for sub in ("images", "sparse/0", "label", "oracle/masks") + (("oracle/label_masks",) if cfg.label_scale > 1
                                                                     else ()):
            (tmp / sub).mkdir(parents=True)
        rec = pycolmap.Reconstruction()
        rec.add_camera_with_trivial_rig(camera_model(cfg))
        labels: list[np.ndarray] = []
        views = _rendered_views(scene, cams, workers)
        for v, cam in track(list(enumerate(cams)), desc="synth views"):
            hits, rgb, ids = next(views)
            name = frame_name(v)
            stem = name[:-4]
            write_png(tmp / "images" / name, rgb)
            write_png(tmp / "oracle" / "masks" / f"{stem}.png", ids)
            if v + 1 in eval_set:
                lrgb, lids, lw, lh = rgb, ids, cfg.width, cfg.height
                if cfg.label_scale > 1:  # the same view cast again at the label resolution
                    s = cfg.label_scale
                    lw, lh = cfg.width * s, cfg.height * s
                    lcam = SynthCamera(K=np.diag([s, s, 1.0]) @ cam.K, w2c=cam.w2c, width=lw, height=lh)
                    lrgb, lids = render_hits(scene, lcam, cast(scene, lcam))
                    write_png(tmp / "oracle" / "label_masks" / f"{stem}.png", lids)
                objs = frame_objects(lids, scene.names)
                n_label_objects += len(objs)
                write_json(tmp / "label" / f"{stem}.json",
                           {"info": {"name": f"{stem}.jpg", "width": lw, "height": lh},
                            "objects": objs}, indent=None)
                write_jpg(tmp / "label" / f"{stem}.jpg", lrgb, cfg.jpeg_quality)
            pix = sample_pixels(hits, ids, budgets[v], cfg.object_point_frac, rng)
            ii, jj = np.divmod(pix, cfg.width)
            kp = np.stack([jj + 0.5, ii + 0.5], axis=1).astype(np.float64)  # [n, 2] COLMAP pixel coords
            xyz = hits.points.reshape(-1, 3)[pix]  # [n, 3]
            if cfg.point_noise > 0:
                xyz = xyz + rng.normal(0.0, cfg.point_noise, size=xyz.shape)
            cols = rgb.reshape(-1, 3)[pix]  # [n, 3] true (view-independent) colours
            labels.append(ids.reshape(-1)[pix].astype(np.int32))
            R, t = cam.w2c[:3, :3], cam.w2c[:3, 3]
            pose = pycolmap.Rigid3d(pycolmap.Rotation3d(R), t)
            rec.add_image_with_trivial_frame(pycolmap.Image(name=name, keypoints=kp, camera_id=1, image_id=v + 1),
                                             pose)
            for k in range(len(pix)):
                rec.add_point3D(xyz[k], pycolmap.Track([pycolmap.TrackElement(v + 1, k)]), cols[k])
        rec.write(str(tmp / "sparse" / "0"))
        point_labels = np.concatenate(labels).astype(np.int32)  # ascending point3D id order (insertion order)
        np.save(tmp / "oracle" / "point_labels.npy", point_labels)
        write_json(tmp / "oracle" / "objects.json", objects_json(scene))
        write_json(tmp / "scene.json", scene_description(cfg, scene))
    log(f"synth: wrote {out_dir} ({cfg.n_views} views {cfg.width}x{cfg.height}, {len(point_labels)} points, "
        f"{len(scene.names)} objects, {len(eval_set)} label frames)")
    return SynthSummary(out_dir=out_dir, kind="lerf", n_views=cfg.n_views, n_points=int(len(point_labels)),
                        n_objects=len(scene.names), n_label_frames=len(eval_set), n_label_objects=n_label_objects)


def scene_description(cfg: SynthConfig, scene: SceneGeometry, extra: dict | None = None) -> dict:
    """Human-readable scene.json: the config, the camera model, and every object with its primitives."""
    K = intrinsics(cfg.width, cfg.height, cfg.fx)
    objs = []
    for oid, name in sorted(scene.all_names.items()):
        prims = [p for p in scene.prims if p.object_id == oid]
        objs.append({"id": oid, "name": name,
                     "primitives": [{"kind": p.kind, "center": list(p.center), "size": list(p.size),
                                     "rgb": list(p.material.rgb), "pattern": p.material.pattern} for p in prims]})
    d = {"generator": "pipeline.synth", "format_version": 1, "config": config_record(cfg),
         "label_frames": list(cfg.label_frames()) if cfg.kind == "lerf" else [],
         "camera": {"model": "PINHOLE", "width": cfg.width, "height": cfg.height, "fx": K[0, 0], "fy": K[1, 1],
                    "cx": K[0, 2], "cy": K[1, 2], "convention": "OpenCV, w2c = COLMAP cam_from_world"},
         "background_ids": "0 = table, floor, walls without a name, sky",
         "objects": objs}
    if extra:
        d.update(extra)
    return d
