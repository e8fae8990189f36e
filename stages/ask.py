"""`opengaff ask SCENE "text"`: the everyday query on a trained scene (2D heatmap, 2D/3D masks, selected PLY)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from pipeline.core.context import StageContext
from pipeline.core.errors import InputError
from pipeline.core.schemas import VIEWS
from pipeline.core.store import open_store
from pipeline.metrics.lerf2d import segment_levels
from pipeline.metrics.report import MetricsConfig
from pipeline.models.trained import load_decoders, load_stage1
from pipeline.preprocess.embedding import EmbedConfig, make_text_encoder
from pipeline.query.answer import QueryConfig, SceneQuerier, answer_view
from pipeline.scene.labels import sanitize_category
from pipeline.scene.ply import write_selected_gaussians

NAME = "ask"
NAMESPACES = ("query", "embed", "metrics")  # metrics: the 2D protocol and mask threshold of the 2D answer


def ask(ctx: StageContext, text: str, view: str | None, out: Path | None) -> None:
    """Answer one free-text query (the CLI's `opengaff ask`) at one view: the query stage's answer
    (pipeline.query.answer.answer_view), and the 2D mask the metrics would score (metrics.protocol's level and
    clean-up, metrics.mask_thresh)."""
    from pipeline.core.viz import heatmap_overlay, mask_overlay, save_png

    scene = ctx.paths.scene
    cfg, embed = ctx.get("query", QueryConfig), ctx.get("embed", EmbedConfig)
    metrics = ctx.get("metrics", MetricsConfig)
    if not text.strip():
        raise InputError("ask: the query text is empty")
    device = ctx.device
    views = open_store(ctx.paths.store("views"), VIEWS)
    names = views.names("names")
    if view is None:
        v = int(np.flatnonzero(views["eval"])[0]) if views["eval"].any() else 0
    else:
        stems = [Path(n).stem for n in names]
        if view not in names and view not in stems:
            raise InputError(f"ask: --view {view!r} is not a view of scene {scene} (e.g. {names[0]})")
        v = names.index(view) if view in names else stems.index(view)
    model = load_stage1(ctx.paths.store("stage1"), device)
    levels, decoders, _ = load_decoders(ctx.paths.store("stage2"), device)
    sq = SceneQuerier(model, decoders, make_text_encoder(embed, ctx.base.seed, device), cfg, device)
    g = model.gaussians
    H, W = views.sizes["H"], views.sizes["W"]
    K = torch.as_tensor(views["K"][v:v + 1], device=device)
    vm = torch.as_tensor(views["w2c"][v:v + 1], device=device)
    a = answer_view(sq, [text], K, vm, W, H)
    rgb = sq.rgb(K, vm, W, H)
    r = a.relevancy[:, 0].cpu().numpy()  # [L, H, W]
    sel = a.selection  # the no-match rule of the query stage and the metrics
    matched = bool(sel.matched[0])
    chosen = sel.selected[0]
    mask3d = a.pred3d[0].cpu().numpy()
    level, masks2d, _ = segment_levels(r, metrics.protocol, metrics.mask_thresh)
    peak = float(r.max())
    mask2d = masks2d[level] if matched else np.zeros((H, W), bool)
    n_sel = int(chosen.sum())
    out = out or ctx.paths.artifacts / "ask" / sanitize_category(text)
    out.mkdir(parents=True, exist_ok=True)
    save_png(out / "heatmap.png", heatmap_overlay(rgb, r[level], vmin=0.0, vmax=1.0))
    save_png(out / "mask2d.png", (mask2d * 255).astype(np.uint8))
    save_png(out / "mask3d.png", (mask3d * 255).astype(np.uint8))
    save_png(out / "overlay3d.png", mask_overlay(rgb, mask3d))
    write_selected_gaussians(out / "selected.ply", g, chosen)
    (out / "answer.json").write_text(json.dumps({
        "scene": scene, "text": text, "view": names[v], "level": levels[level], "peak_relevancy": round(peak, 4),
        "max_gaussian_relevancy": round(float(sel.max_relevancy[0]), 4), "matched": matched,
        "n_selected": n_sel, "n_gaussians": int(len(g["means"]))}, indent=2) + "\n")
    if not matched:
        print(f"'{text}': no match in {scene} (best Gaussian relevancy {float(sel.max_relevancy[0]):.3f} <= "
              f"{cfg.selection.no_match}); empty results in {out}")
    else:
        print(f"'{text}': {n_sel} of {len(g['means'])} Gaussians selected (level {levels[sel.level[0]]}), peak 2D "
              f"relevancy {peak:.3f}, 2D answer at level {levels[level]} in {names[v]}; results in {out}")
