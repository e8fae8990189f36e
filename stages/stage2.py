"""Stage 2: codebook attention per level (stage 1 frozen), trained on sampled masked pixels -> stage2.zarr."""

from __future__ import annotations

import numpy as np
import torch

from pipeline.core.atomic import write_csv
from pipeline.core.context import StageContext
from pipeline.core.progress import log
from pipeline.core.schemas import CODEBOOK, FEATURES, MASKS, STAGE2, VIEWS
from pipeline.core.store import StoreWriter, open_store
from pipeline.models.trained import decoder_states_to_arrays, load_stage1
from pipeline.train.stage2 import Stage2Config, Stage2Data, build_pools, train_stage2
from pipeline.train.supervision import check_same_scene, row_index

NAME = "stage2"
NAMESPACES = ("stage2",)


def run(ctx: StageContext) -> None:
    cfg, seed = ctx.get("stage2", Stage2Config), ctx.base.seed
    device = ctx.device
    views = open_store(ctx.paths.store("views"), VIEWS)
    masks = open_store(ctx.paths.store("masks"), MASKS)
    feats = open_store(ctx.paths.store("features"), FEATURES)
    cb = open_store(ctx.paths.store("codebook"), CODEBOOK)
    for s in (masks, feats, cb):
        check_same_scene(views, s)
    model = load_stage1(ctx.paths.store("stage1"), device)
    rows = row_index(masks, model.levels)  # [V, L, H, W] rows into features
    K = torch.as_tensor(views["K"], device=device)  # [V, 3, 3]
    w2c = torch.as_tensor(views["w2c"], device=device)  # [V, 4, 4]
    pools = build_pools(model.gaussians, model.field, model.levels, K, w2c, views.sizes["W"], views.sizes["H"], rows,
                        np.flatnonzero(views["train"]).tolist(), cfg.pool_per_view, seed)
    data = Stage2Data(tuple(pools), feats["features"], cb["centroids"])
    res = train_stage2(data, cfg, device, ckpt_dir=ctx.paths.checkpoints(NAME), seed=seed)
    arrays, meta = decoder_states_to_arrays({r.level: r.state for r in res.levels})
    with StoreWriter(ctx.paths.store("stage2"), STAGE2, stage=NAME, params=ctx.resolved(stage2=cfg),
                     attrs={"scene": ctx.paths.scene, "levels": list(model.levels), "decoders": meta,
                            "final_cos": {r.level: round(float(r.final_cos), 6) for r in res.levels}}) as w:
        w.write("usage", np.stack([r.usage for r in res.levels]).astype(np.int64))
        for k, a in sorted(arrays.items()):
            w.write(k, a)
    write_csv(ctx.paths.plot("stage2_curves.csv"), ["level", "step", "loss", "l_lang", "l_entropy", "cos"],
              ([lvl, int(c.step[i]), *(f"{float(x[i]):.6f}" for x in (c.loss, c.l_lang, c.l_entropy, c.cos))]
               for lvl, c in ((r.level, r.curves) for r in res.levels) for i in range(len(c.step))))
    write_csv(ctx.paths.plot("stage2_codebook_usage.csv"), ["level", "entry", "count"],
              ([r.level, j, int(n)] for r in res.levels for j, n in enumerate(r.usage.tolist())))
    import shutil

    shutil.rmtree(ctx.paths.checkpoints(NAME), ignore_errors=True)
    log("[stage2] " + ", ".join(f"{r.level}: cos={r.final_cos:.3f} entropy={r.final_entropy:.3f} "
                                f"used {int((r.usage > 0).sum())}/{len(r.usage)} entries" for r in res.levels))
