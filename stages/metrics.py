"""Score the queries: LERF-OVS 2D mIoU + localization, 3D mIoU + Acc@0.25, point mIoU/mAcc -> data/metrics/<scene>.json."""

from __future__ import annotations

import json

from pipeline.core.atomic import atomic_dir, write_text
from pipeline.core.context import StageContext
from pipeline.core.progress import log
from pipeline.core.schemas import QUERY
from pipeline.core.store import open_store
from pipeline.metrics.report import (
    MetricsConfig,
    score_absent,
    score_pairs,
    score_points,
    summary,
    write_pair_csv,
    write_pictures,
    write_point_plys,
)

NAME = "metrics"
NAMESPACES = ("metrics",)


def run(ctx: StageContext) -> None:
    cfg = ctx.get("metrics", MetricsConfig)
    q = open_store(ctx.paths.store("query"), QUERY)
    pairs = score_pairs(q, cfg)
    res = summary(pairs, score_points(q), score_absent(q))
    write_text(ctx.paths.metrics(), json.dumps(res, indent=2, sort_keys=True) + "\n")
    write_pair_csv(ctx.paths.plot("queries.csv"), pairs)
    with atomic_dir(ctx.paths.pictures) as pics:  # the old pictures stay whole until every new one is written
        n = write_pictures(pics, q, pairs) if cfg.pictures else 0
        write_point_plys(pics, q)
    log(f"[metrics] wrote {n} eval pictures to {ctx.paths.pictures}")
    parts = []
    if "lerf2d" in res:
        parts.append(f"2D mIoU {res['lerf2d']['miou']:.3f} loc {res['lerf2d']['loc_acc']:.3f}")
        parts.append(f"3D mIoU {res['lerf3d']['miou']:.3f} Acc@0.25 {res['lerf3d']['acc_25']:.3f}")
    for name, pm in res.get("points", {}).items():
        parts.append(f"points[{name}] mIoU {pm['miou']} mAcc {pm['macc']}")
    log(f"[metrics] {ctx.paths.scene}: " + "; ".join(parts))
