"""ScanNet-layout scene writer, as OpenGaussian distributes a scene (issue 8).

    color/<n>.jpg            JPEG (Pillow, quality cfg.jpeg_quality), n = i * cfg.frame_stride, i = 0..n_views-1
    pose/<n>.txt             4x4 camera-to-world, OpenCV axes, '%f' rows (ScanNet SensorData format)
    intrinsic/intrinsic_color.txt   4x4
    <scene>_vh_clean_2.ply          mesh: x y z float, red green blue alpha uchar; triangle faces
    <scene>_vh_clean_2.labels.ply   same vertices + 'label' ushort = NYU40 id (0 = unannotated)
    points3d.ply             the same vertices in 3DGS's fetchPly format (x y z nx ny nz red green blue)
    transforms_train.json    Blender/NeRF convention: c2w with the y and z axes negated; file_path 'color/<n>'
                             without extension, as OpenGaussian's scripts/scannet2blender.py writes it
    oracle/masks/<n>.png, oracle/objects.json, oracle/point_labels.npy (oracle id per mesh vertex), scene.json
<scene> is out_dir.name. Frame naming: with frame_stride 1 the frames are a raw export 0..N-1 and a consumer takes
every 20th (200 frames -> 10 kept); frame_stride 20 mimics OpenScene's export (0, 20, 40, ... already skipped).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from pipeline.core.errors import ParamError
from pipeline.core.progress import log, track
from pipeline.scene.axes import blender_from_opencv
from pipeline.synth.config import SynthConfig
from pipeline.synth.geometry import Primitive, SceneGeometry, rowmul
from pipeline.synth.io import atomic_dir, write_jpg, write_json, write_ply, write_png
from pipeline.synth.lerf import SynthSummary, objects_json, scene_description
from pipeline.synth.render import SynthCamera, cast, intrinsics, look_at, render_hits, shade, to_uint8
from pipeline.synth.scenes import NYU40, ROOM, build_scene

_AXIS = {"x": 0, "y": 1, "z": 2}


def room_cameras(cfg: SynthConfig) -> list[SynthCamera]:
    """One smooth loop through the room at eye height, looking across it and slightly down (a handheld scan).

    c2w is rounded to the 6 decimals the pose files hold, and rendering uses exactly that pose.
    """
    rng = np.random.default_rng([cfg.seed, 3])
    X, Y, _ = ROOM
    mid = np.array([X / 2, Y / 2])
    K = intrinsics(cfg.width, cfg.height, cfg.fx)
    cams = []
    ph = rng.uniform(0, 2 * math.pi, size=3)
    for k in range(cfg.n_views):
        th = 2 * math.pi * k / cfg.n_views
        eye = np.array([mid[0] + 1.4 * math.cos(th), mid[1] + 1.0 * math.sin(th),
                        1.45 + 0.08 * math.sin(3 * th + ph[0])])
        d = th + math.pi + 0.45 * math.sin(2 * th + ph[1])
        target = np.array([mid[0] + 1.7 * math.cos(d), mid[1] + 1.3 * math.sin(d), 0.75 + 0.2 * math.sin(th + ph[2])])
        c2w = np.linalg.inv(look_at(eye, target))
        c2w = np.round(c2w, 6) + 0.0  # + 0.0 turns -0.0 into 0.0
        c2w[3] = (0.0, 0.0, 0.0, 1.0)
        cams.append(SynthCamera(K=K, w2c=np.linalg.inv(c2w), width=cfg.width, height=cfg.height))
    return cams


def contains(prim: Primitive, pts: np.ndarray, tol: float) -> np.ndarray:
    """Points [N, 3] inside prim grown by tol (surfaces touching count as inside) -> bool [N]."""
    q = rowmul(pts - prim.c, prim.R)
    s = prim.s
    if prim.kind == "box":
        return (np.abs(q) <= s + tol).all(axis=1)
    if prim.kind == "cylinder":
        return (q[:, 0] ** 2 + q[:, 1] ** 2 <= (s[0] + tol) ** 2) & (np.abs(q[:, 2]) <= s[2] + tol)
    return ((q / (s + tol)) ** 2).sum(axis=1) <= 1.0


def _face_grid(prim: Primitive, face: str, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices at cell centres of one box face -> (local points [n, 3], local normal [3], triangles [m, 3])."""
    sign, a = (1.0 if face[0] == "+" else -1.0), _AXIS[face[1]]
    u, v = [i for i in range(3) if i != a]
    half = prim.s
    nu = max(1, int(math.ceil(2 * half[u] / spacing)))
    nv = max(1, int(math.ceil(2 * half[v] / spacing)))
    gu = -half[u] + (np.arange(nu) + 0.5) * (2 * half[u] / nu)
    gv = -half[v] + (np.arange(nv) + 0.5) * (2 * half[v] / nv)
    q = np.zeros((nu, nv, 3))
    q[..., u] = gu[:, None]
    q[..., v] = gv[None, :]
    q[..., a] = sign * half[a]
    n = np.zeros(3)
    n[a] = sign
    idx = np.arange(nu * nv).reshape(nu, nv)
    a00, a10, a11, a01 = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    tris = np.concatenate([np.stack([a00, a10, a11], -1).reshape(-1, 3), np.stack([a00, a11, a01], -1).reshape(-1, 3)])
    eu, ev = np.eye(3)[u], np.eye(3)[v]
    if np.dot(np.cross(eu, ev), n) < 0:  # counter-clockwise seen from outside
        tris = tris[:, [0, 2, 1]]
    return q.reshape(-1, 3), n, tris


def room_mesh(scene: SceneGeometry, n_target: int) -> dict[str, np.ndarray]:
    """Visible-surface mesh of the room's boxes, ~n_target vertices; vertices inside another solid are dropped."""
    faces_of = [(p, f) for p in scene.prims if p.kind == "box" for f in p.mesh_faces]
    area = sum(4 * np.prod([p.s[i] for i in range(3) if i != _AXIS[f[1]]]) for p, f in faces_of)
    spacing = math.sqrt(area / n_target)
    xyz, nrm, col, oid, tris = [], [], [], [], []
    base = 0
    for p, f in faces_of:
        q, n_loc, t = _face_grid(p, f, spacing)
        w = rowmul(q, p.R.T) + p.c  # [n, 3] world
        keep = np.ones(len(w), bool)
        for other in scene.prims:
            if other is not p:
                keep &= ~contains(other, w, 1e-4)
        remap = np.full(len(w), -1, np.int64)
        remap[keep] = base + np.arange(int(keep.sum()))
        t = remap[t]
        tris.append(t[(t >= 0).all(axis=1)])
        xyz.append(w[keep])
        nrm.append(np.broadcast_to(p.R @ n_loc, (int(keep.sum()), 3)))
        col.append(to_uint8(shade(scene, p, q[keep])))
        oid.append(np.full(int(keep.sum()), p.object_id, np.int32))
        base += int(keep.sum())
    return {"xyz": np.concatenate(xyz), "normal": np.concatenate(nrm), "rgb": np.concatenate(col),
            "oid": np.concatenate(oid), "faces": np.concatenate(tris)}


def _mat_txt(m: np.ndarray) -> str:
    return "".join(" ".join(f"{x + 0.0:f}" for x in row) + "\n" for row in m)


def write_scannet_scene(out_dir: Path, cfg: SynthConfig) -> SynthSummary:
    """Render and write a ScanNet-layout room into out_dir (replaced atomically); see the module docstring."""
    cfg.validate()
    if cfg.kind != "scannet":
        raise ParamError(f"synth config field 'kind': write_scannet_scene needs 'scannet', got {cfg.kind!r}")
    out_dir = Path(out_dir)
    scene_id = out_dir.name
    scene = build_scene(cfg.objects)
    cams = room_cameras(cfg)
    mesh = room_mesh(scene, cfg.n_points)
    K = intrinsics(cfg.width, cfg.height, cfg.fx)
    nyu = np.array([NYU40[scene.names[k]] if k else 0 for k in range(max(scene.names) + 1)], np.uint16)
    with atomic_dir(out_dir) as tmp:
        for sub in ("color", "pose", "intrinsic", "oracle/masks"):
            (tmp / sub).mkdir(parents=True)
        frames = []
        for i, cam in track(list(enumerate(cams)), desc="synth frames"):
            stem = str(i * cfg.frame_stride)
            rgb, ids = render_hits(scene, cam, cast(scene, cam))
            write_jpg(tmp / "color" / f"{stem}.jpg", rgb, cfg.jpeg_quality)
            write_png(tmp / "oracle" / "masks" / f"{stem}.png", ids)
            c2w = cam.c2w
            c2w_file = np.round(c2w, 6) + 0.0
            (tmp / "pose" / f"{stem}.txt").write_text(_mat_txt(c2w_file))
            frames.append({"file_path": f"color/{stem}", "transform_matrix": blender_from_opencv(c2w_file).tolist()})
        K4 = np.eye(4)
        K4[:3, :3] = K
        (tmp / "intrinsic" / "intrinsic_color.txt").write_text(_mat_txt(K4))
        write_json(tmp / "transforms_train.json",
                   {"camera_angle_x": 2 * math.atan(cfg.width / (2 * K[0, 0])), "fl_x": K[0, 0], "fl_y": K[1, 1],
                    "cx": K[0, 2], "cy": K[1, 2], "w": cfg.width, "h": cfg.height, "frames": frames}, indent=4)
        n = len(mesh["xyz"])
        common = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1"),
                  ("alpha", "u1")]
        v = np.empty(n, dtype=common)
        for k, name in enumerate("xyz"):
            v[name] = mesh["xyz"][:, k]
        for k, name in enumerate(("red", "green", "blue")):
            v[name] = mesh["rgb"][:, k]
        v["alpha"] = 255
        write_ply(tmp / f"{scene_id}_vh_clean_2.ply", v, mesh["faces"])
        vl = np.empty(n, dtype=common + [("label", "<u2")])
        for name in v.dtype.names:
            vl[name] = v[name]
        vl["label"] = nyu[mesh["oid"]]
        write_ply(tmp / f"{scene_id}_vh_clean_2.labels.ply", vl, mesh["faces"])
        g = np.empty(n, dtype=[(c, "<f4") for c in ("x", "y", "z", "nx", "ny", "nz")]
                     + [(c, "u1") for c in ("red", "green", "blue")])
        for k, name in enumerate(("x", "y", "z")):
            g[name] = mesh["xyz"][:, k]
        for k, name in enumerate(("nx", "ny", "nz")):
            g[name] = mesh["normal"][:, k]
        for k, name in enumerate(("red", "green", "blue")):
            g[name] = mesh["rgb"][:, k]
        write_ply(tmp / "points3d.ply", g)
        np.save(tmp / "oracle" / "point_labels.npy", mesh["oid"].astype(np.int32))
        write_json(tmp / "oracle" / "objects.json", objects_json(scene))
        write_json(tmp / "scene.json", scene_description(cfg, scene, {
            "scene_id": scene_id, "nyu40": {str(k): int(nyu[k]) for k in sorted(scene.names)},
            "background_ids": "0 = sky (no ceiling); every surface has an object id",
            "frames": "color/<i*frame_stride>.jpg for i in 0..n_views-1"}))
    log(f"synth: wrote {out_dir} ({cfg.n_views} frames {cfg.width}x{cfg.height}, {n} mesh vertices, "
        f"{len(mesh['faces'])} faces, {len(scene.names)} objects)")
    return SynthSummary(out_dir=out_dir, kind="scannet", n_views=cfg.n_views, n_points=n,
                        n_objects=len(scene.names), n_label_frames=0, n_label_objects=0)
