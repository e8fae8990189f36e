"""Tile intersection lists: gsplat's box rule and depth order, checked against a brute-force double loop."""

from __future__ import annotations

import math

import pytest
import torch

from pipeline.render.projection import project_gaussians
from pipeline.render.testing import random_scene
from pipeline.render.tiles import build_tile_plan


def _proj(s):
    return project_gaussians(
        s.means, s.quats, s.scales, s.opacities, s.viewmats, s.Ks, s.width, s.height,
        eps2d=0.3, near_plane=0.01, far_plane=1e10, radius_clip=0.0,
    )  # fmt: skip


def _brute_lists(proj, width: int, height: int, ts: int) -> dict[tuple[int, int], list[int]]:
    """(camera, tile) -> flat Gaussian ids, by the rule in IntersectTile.cu written out per Gaussian."""
    C, N = proj.depths.shape
    tw, th = math.ceil(width / ts), math.ceil(height / ts)
    lists: dict[tuple[int, int], list[tuple[float, int]]] = {}
    for c in range(C):
        for n in range(N):
            rx, ry = proj.radii[c, n].tolist()
            if rx <= 0 or ry <= 0:
                continue
            mx, my = proj.means2d[c, n].tolist()
            x0 = min(max(0, math.floor(mx / ts - rx / ts)), tw)
            x1 = min(max(0, math.ceil(mx / ts + rx / ts)), tw)
            y0 = min(max(0, math.floor(my / ts - ry / ts)), th)
            y1 = min(max(0, math.ceil(my / ts + ry / ts)), th)
            for ty in range(y0, y1):
                for tx in range(x0, x1):
                    lists.setdefault((c, ty * tw + tx), []).append((float(proj.depths[c, n]), c * N + n))
    return {k: [i for _, i in sorted(v)] for k, v in lists.items()}  # sorted by (depth, index)


@pytest.mark.parametrize("ts", [4, 16])
def test_lists_match_brute_force(ts: int) -> None:
    s = random_scene(120, width=37, height=29, n_cameras=2, spread=1.5, seed=5)
    proj = _proj(s)
    plan = build_tile_plan(proj.means2d, proj.radii, proj.depths, s.width, s.height, tile_size=ts)
    brute = _brute_lists(proj, s.width, s.height, ts)
    offs = plan.isect_offsets.reshape(-1).tolist() + [plan.flatten_ids.numel()]
    got = {}
    for t in range(len(offs) - 1):
        if offs[t + 1] > offs[t]:
            got[(t // plan.n_tiles, t % plan.n_tiles)] = plan.flatten_ids[offs[t] : offs[t + 1]].tolist()
    assert got == brute
    assert plan.tiles_per_gauss.reshape(-1).sum() == plan.flatten_ids.numel()


def test_depth_ties_keep_index_order() -> None:
    s = random_scene(6, seed=6)
    means = torch.tensor([[0.0, 0.0, 4.0]]).repeat(6, 1)  # same place, same depth
    proj = project_gaussians(
        means, s.quats, s.scales, torch.full((6,), 0.5), s.viewmats, s.Ks, s.width, s.height,
        eps2d=0.3, near_plane=0.01, far_plane=1e10, radius_clip=0.0,
    )  # fmt: skip
    plan = build_tile_plan(proj.means2d, proj.radii, proj.depths, s.width, s.height, tile_size=16)
    for b in plan.batches:
        for row in b.gauss.tolist():
            ids = [i for i in row if i != plan.pad_id]
            assert ids == sorted(ids)


@pytest.mark.parametrize("budget", [1, 5000, 1 << 20])
def test_batches_cover_each_nonempty_tile_once_within_budget(budget: int) -> None:
    s = random_scene(300, n_cameras=2, seed=7)
    proj = _proj(s)
    plan = build_tile_plan(proj.means2d, proj.radii, proj.depths, s.width, s.height, 8, budget)
    per_tile = torch.bincount(
        torch.repeat_interleave(torch.arange(plan.isect_offsets.numel()),
                                torch.diff(torch.cat([plan.isect_offsets.reshape(-1), torch.tensor([plan.flatten_ids.numel()])]))),
        minlength=plan.isect_offsets.numel(),
    )  # fmt: skip
    seen = torch.cat([b.tiles for b in plan.batches])
    assert sorted(seen.tolist()) == torch.nonzero(per_tile).flatten().tolist()
    for b in plan.batches:
        B, K = b.gauss.shape
        assert B == 1 or B * 64 * K <= budget
        assert K == int(per_tile[b.tiles].max())
        listed = (b.gauss != plan.pad_id).sum(1)
        assert torch.equal(listed, per_tile[b.tiles])
