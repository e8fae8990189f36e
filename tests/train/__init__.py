"""A tiny synthetic stage-1 scene shared by the training tests: coloured spheres seen by a ring of cameras.

Images are ray-cast analytically (flat colour with a little Lambert shading, black background); the id map
gives LD supervision: level s and m = one mask per sphere, level l = spheres merged in pairs; each mask of
each view gets its own code row (the group's code plus a little per-view noise, like real CLIP features).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.core.params import deep_merge, from_dict
from pipeline.train.stage1_config import Stage1Config, Stage1Data


@pytest.fixture()
def one_thread():
    """Tiny renders are dominated by thread hand-offs: on the shared 2-core box one intra-op thread is ~4x
    faster than two. (Import this fixture into a test module and mark the module `usefixtures`.)"""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)

def stage1_cfg(*layers: dict, **groups: dict) -> Stage1Config:
    """A Stage1Config built as params.yaml's `stage1:` is (from_dict: types and ranges checked), from nested
    mappings ({"schedule": {"iterations": 8}, ...}); each layer, then `groups`, overrides the ones before."""
    merged: dict = {}
    for layer in (*layers, groups):
        merged = deep_merge(merged, layer)
    return from_dict(Stage1Config, merged, "stage1")


SPHERES = np.array([[0.0, 0.0, 0.0, 0.45], [0.75, 0.35, 0.1, 0.3], [-0.6, 0.55, -0.05, 0.33],
                    [0.1, -0.75, 0.15, 0.35]])  # x, y, z, radius
COLOURS = np.array([[0.9, 0.15, 0.1], [0.1, 0.8, 0.2], [0.15, 0.3, 0.95], [0.95, 0.85, 0.1]])


def look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """OpenCV world-to-camera for a camera at `centre` looking at `target`, world z up."""
    z = target - centre
    z = z / np.linalg.norm(z)
    x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = R, -R @ centre
    return m


def render_spheres(K: np.ndarray, w2c: np.ndarray, W: int, H: int) -> tuple[np.ndarray, np.ndarray]:
    """(rgb float [H,W,3], id int [H,W], 0 = background) by ray casting every pixel centre."""
    c2w = np.linalg.inv(w2c)
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    d = d_cam @ c2w[:3, :3].T
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    o = c2w[:3, 3]
    best = np.full((H, W), np.inf)
    ids = np.zeros((H, W), np.int64)
    rgb = np.zeros((H, W, 3))
    light = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    for k, (cx, cy, cz, r) in enumerate(SPHERES):
        oc = o - np.array([cx, cy, cz])
        b = (d * oc).sum(-1)
        disc = b * b - (oc @ oc - r * r)
        t = -b - np.sqrt(np.maximum(disc, 0))
        hit = (disc > 0) & (t > 0) & (t < best)
        p = o + t[..., None] * d
        n = (p - np.array([cx, cy, cz])) / r
        shade = 0.6 + 0.4 * np.clip((n * light).sum(-1), 0, 1)
        best[hit] = t[hit]
        ids[hit] = k + 1
        rgb[hit] = COLOURS[k] * shade[hit, None]
    return rgb, ids


def make_scene(n_views: int = 10, W: int = 40, H: int = 30, eval_idx: tuple[int, ...] = (2, 7),
               n_points: int = 40, d: int = 16, seed: int = 0) -> Stage1Data:
    rng = np.random.default_rng(seed)
    K = np.array([[36.0, 0, W / 2], [0, 36.0, H / 2], [0, 0, 1]])
    angles = np.linspace(0, 2 * np.pi, n_views, endpoint=False)
    centres = np.stack([3.2 * np.cos(angles), 3.2 * np.sin(angles), 1.0 + 0.3 * np.sin(3 * angles)], 1)
    w2c = np.stack([look_at(c, np.zeros(3)) for c in centres])
    imgs, idmaps = zip(*(render_spheres(K, m, W, H) for m in w2c))
    images = (np.clip(np.stack(imgs), 0, 1) * 255 + 0.5).astype(np.uint8)
    ids = np.stack(idmaps)  # [V, H, W]
    # sparse points: noisy samples on each sphere's surface, coloured like it
    pts, cols = [], []
    for k, (cx, cy, cz, r) in enumerate(SPHERES):
        dirs = rng.normal(size=(n_points, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        pts.append(np.array([cx, cy, cz]) + r * dirs + rng.normal(scale=0.01, size=(n_points, 3)))
        cols.append(np.tile(COLOURS[k] * 255, (n_points, 1)))
    # LD codes: level -> object id -> group; one row per (view, level, group present in the view)
    groups = {0: {1: 0, 2: 1, 3: 2, 4: 3}, 1: {1: 0, 2: 1, 3: 2, 4: 3}, 2: {1: 0, 2: 0, 3: 1, 4: 1}}
    group_code = rng.normal(size=(3, 4, d))
    codes, ld_index = [], np.full((n_views, 3, H, W), -1, np.int32)
    for v in range(n_views):
        for lv in range(3):
            for g in sorted(set(groups[lv].values())):
                mask = np.isin(ids[v], [o for o, gg in groups[lv].items() if gg == g])
                if mask.any():
                    ld_index[v, lv][mask] = len(codes)
                    codes.append(group_code[lv, g] + rng.normal(scale=0.05, size=d))
    train = np.array([i for i in range(n_views) if i not in eval_idx], np.int64)
    return Stage1Data(images=images, K=np.tile(K, (n_views, 1, 1)).astype(np.float32),
                      w2c=w2c.astype(np.float32), train_idx=train, eval_idx=np.array(eval_idx, np.int64),
                      points_xyz=np.concatenate(pts).astype(np.float32),
                      points_rgb=np.concatenate(cols).round().astype(np.uint8), ld_index=ld_index,
                      codes=np.array(codes, np.float32).reshape(-1, d))
