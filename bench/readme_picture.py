"""The README's picture: chosen (frame, query) rows of a scene's eval panels, from its query.zarr and metrics.

    python bench/readme_picture.py [--scene demo] [--frame frame_00006] [--queries "red apple" "green apple"]
                                   [--out data/readme/demo_queries.png]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from bench.common import ROOT
from pipeline.core.schemas import QUERY
from pipeline.core.store import open_store
from pipeline.core.viz import eval_panel, save_png
from pipeline.metrics.report import MetricsConfig, score_pairs


def main(argv: list[str] | None = None) -> Path:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scene", default="demo")
    p.add_argument("--frame", default="frame_00006")
    p.add_argument("--queries", nargs="+", default=["red apple", "green apple", "stack of books"])
    p.add_argument("--out", type=Path, default=ROOT / "data" / "readme" / "demo_queries.png")
    a = p.parse_args(argv)
    q = open_store(ROOT / "data" / "artifacts" / a.scene / "query.zarr", QUERY)
    pairs = score_pairs(q, MetricsConfig())
    frames = q.names("frames")
    fi = frames.index(a.frame)
    rgb, rel, gt, pred3d = q.array("rgb")[fi], q.array("relevancy"), q.array("gt"), q.array("pred3d")
    ceil = q.array("ceiling_pred3d") if "ceiling_pred3d" in q else None
    rows = []
    for i, pr in enumerate(pairs):
        if pr.frame != a.frame or pr.category not in a.queries:
            continue
        c = "" if pr.c3d is None else f" (ceiling {pr.c3d.iou:.2f})"
        rows.append(eval_panel(np.asarray(rgb), np.asarray(gt[i]), np.asarray(rel[i, pr.r2d.level], np.float32),
                               pr.r2d.pred_mask, np.asarray(pred3d[i]),
                               f'"{pr.category}": 2D IoU {pr.r2d.iou:.2f}, 3D IoU {pr.r3d.iou:.2f}{c}',
                               ceiling3d=None if ceil is None else np.asarray(ceil[i]), tile_width=240))
    if not rows:
        raise SystemExit(f"no pair of {a.queries} in {a.frame} of {a.scene}")
    return save_png(a.out, np.concatenate(rows, 0))


if __name__ == "__main__":
    print(main())
