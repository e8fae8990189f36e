"""Stage 1: 3DGS appearance, then jointly the Gaussian Feature Field with its semantic opacity -> stage1.zarr."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np

from pipeline.core.atomic import atomic_path, write_csv, write_text
from pipeline.core.context import StageContext
from pipeline.core.errors import InputError
from pipeline.core.progress import log
from pipeline.core.schemas import MASKS, PCA, STAGE1, VIEWS
from pipeline.core.store import StoreWriter, open_store
from pipeline.scene.ply import write_gaussian_ply
from pipeline.train.stage1 import Stage1Config, Stage1Data, train_stage1
from pipeline.train.supervision import check_same_scene, row_index

NAME = "stage1"
NAMESPACES = ("stage1",)
CURVE_KEYS = ("step", "loss", "l_pho", "l_ld", "psnr", "ld_cos", "n_gaussians")


def _num(x: float) -> float | None:
    return None if x is None or not math.isfinite(float(x)) else round(float(x), 6)


def run(ctx: StageContext) -> None:
    cfg = ctx.get("stage1", Stage1Config)
    views = open_store(ctx.paths.store("views"), VIEWS)
    masks = open_store(ctx.paths.store("masks"), MASKS)
    pca = open_store(ctx.paths.store("pca"), PCA)
    check_same_scene(views, masks)
    check_same_scene(views, pca)
    if masks.sizes["V"] != views.sizes["V"] or (masks.sizes["H"], masks.sizes["W"]) != (views.sizes["H"], views.sizes["W"]):
        raise InputError(f"{masks.path}: {masks.sizes['V']} views of {masks.sizes['W']}x{masks.sizes['H']} do not "
                         f"match {views.path} ({views.sizes['V']} of {views.sizes['W']}x{views.sizes['H']})")
    if views.attrs.get("kind") == "scannet" and not cfg.appearance.frozen_points:
        log("[stage1] ScanNet scene: frozen_points is the protocol's default; set stage1.appearance.frozen_points: "
            "true")
    data = Stage1Data(
        images=views["images"], K=views["K"], w2c=views["w2c"],
        train_idx=np.flatnonzero(views["train"]), eval_idx=np.flatnonzero(views["eval"]),
        points_xyz=views["points_xyz"], points_rgb=views["points_rgb"],
        ld_index=row_index(masks, tuple(cfg.field.levels)), codes=pca["codes"].astype(np.float32))
    res = train_stage1(data, cfg, ctx.device, ckpt_dir=ctx.paths.checkpoints(NAME), seed=ctx.base.seed)
    params = ctx.resolved(stage1=cfg)
    with StoreWriter(ctx.paths.store("stage1"), STAGE1, stage=NAME, params=params,
                     attrs={"scene": ctx.paths.scene, "levels": list(res.levels), "scene_scale": res.scene_scale,
                            "ld_dim": cfg.field.ld_dim, "iterations": res.iterations_done,
                            "feature_source": cfg.ablation.feature_source,
                            "ld_supervision": cfg.ablation.ld_supervision,
                            "semantic_opacity": cfg.ablation.semantic_opacity}) as w:
        for k, a in res.gaussians.items():
            w.write(k, a)
        for k, a in sorted(res.field_state.items()):
            w.write(f"field.{k}", a)
        if res.sem_support is not None:
            w.write("sem_support", res.sem_support)
    g = res.gaussians
    with atomic_path(ctx.paths.artifacts / "stage1.ply") as tmp:
        write_gaussian_ply(tmp, g["means"], g["quats"], g["scales"], g["opacities"], g["sh0"], g["shN"])
    write_csv(ctx.paths.plot("stage1_curves.csv"), CURVE_KEYS,
              ([_num(c.get(k)) for k in CURVE_KEYS] for c in res.curves))  # None (not logged, not finite): empty
    write_text(ctx.paths.metrics(NAME), json.dumps({k: _num(v) for k, v in sorted(res.metrics.items())}, indent=2) + "\n")
    shutil.rmtree(ctx.paths.checkpoints(NAME), ignore_errors=True)
    log(f"[stage1] {len(g['means'])} Gaussians; eval " + ", ".join(f"{k}={v:.4g}" for k, v in sorted(res.metrics.items())))
