"""`opengaff ask SCENE "text"`: the everyday query on a trained scene (2D heatmap, 2D/3D masks, selected PLY)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from pipeline.cli import StageContext
from pipeline.embedding import EmbedConfig, make_text_encoder
from pipeline.errors import InputError
from pipeline.evaluation import QueryConfig
from pipeline.labels import sanitize_category
from pipeline.metrics.lerf2d import predict_mask
from pipeline.models.ply import write_gaussian_ply
from pipeline.query import gaussian_relevancy, relevancy_maps, render_selection_mask, select_gaussians
from pipeline.schemas import VIEWS
from pipeline.store import open_store
from pipeline.train.stage1 import gaussian_ld_features, render_rgb
from pipeline.train.stage1_eval import render_ld_levels
from pipeline.trained import load_decoders, load_stage1

NAME = "ask"
NAMESPACES = ("query", "embed")


def ask(ctx: StageContext, text: str, view: str | None, out: Path | None) -> None:
    """Answer one free-text query (the CLI's `opengaff ask`)."""
    from pipeline.viz import heatmap_overlay, mask_overlay, save_png

    scene = ctx.paths.scene
    cfg, embed = ctx.get("query", QueryConfig), ctx.get("embed", EmbedConfig)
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
    enc = make_text_encoder(embed, ctx.base.seed, device)
    pos = torch.as_tensor(enc.encode_text([text]), device=device)
    neg = torch.as_tensor(enc.encode_text(list(cfg.negatives)), device=device)
    g = model.gaussians
    H, W = views.sizes["H"], views.sizes["W"]
    K = torch.as_tensor(views["K"][v:v + 1], device=device)
    vm = torch.as_tensor(views["w2c"][v:v + 1], device=device)
    with torch.no_grad():
        rgb = (render_rgb(g, K, vm, W, H)[0][0].clamp(0, 1) * 255).round().to(torch.uint8).cpu().numpy()
        m_nld = gaussian_ld_features(g, model.field)  # [N, L, d] once, as the query stage
        m = m_nld.permute(1, 0, 2).contiguous()  # [L, N, d]
        ld = render_ld_levels(g, m_nld, K, vm, W, H)[0]  # [L, H, W, d]
        rel2d = relevancy_maps(ld, decoders, pos, neg, cfg.temperature)[:, 0]  # [L, H, W]
        opac = torch.sigmoid(g["opacities"])
        sel = select_gaussians(gaussian_relevancy(m, decoders, pos, neg, cfg.temperature), cfg.selection, opac)
        chosen = sel.selected[0]
        mask3d = render_selection_mask(g["means"], g["quats"], torch.exp(g["scales"]), opac, chosen, vm[0], K[0],
                                       W, H, cfg.alpha_thresh).cpu().numpy()
    r = rel2d.cpu().numpy()
    level = int(r.max(axis=(1, 2)).argmax())
    peak = float(r.max())
    mask2d = predict_mask(r[level])[0] if peak > 0.5 else np.zeros((H, W), bool)
    n_sel = int(chosen.sum())
    out = out or ctx.paths.artifacts / "ask" / sanitize_category(text)
    out.mkdir(parents=True, exist_ok=True)
    save_png(out / "heatmap.png", heatmap_overlay(rgb, r[level], vmin=0.0, vmax=1.0))
    save_png(out / "mask2d.png", (mask2d * 255).astype(np.uint8))
    save_png(out / "mask3d.png", (mask3d * 255).astype(np.uint8))
    save_png(out / "overlay3d.png", mask_overlay(rgb, mask3d))
    idx = chosen.nonzero().squeeze(1).cpu()
    arr = {k: g[k].detach().cpu()[idx].numpy() for k in ("means", "quats", "scales", "opacities", "sh0", "shN")}
    write_gaussian_ply(out / "selected.ply", arr["means"], arr["quats"], arr["scales"], arr["opacities"],
                       arr["sh0"], arr["shN"])
    (out / "answer.json").write_text(json.dumps({
        "scene": scene, "text": text, "view": names[v], "level": levels[level], "peak_relevancy": round(peak, 4),
        "n_selected": n_sel, "n_gaussians": int(len(g["means"]))}, indent=2) + "\n")
    if n_sel == 0 and peak <= 0.5:
        print(f"'{text}': nothing in {scene} matches (peak relevancy {peak:.3f} <= 0.5); empty results in {out}")
    else:
        print(f"'{text}': {n_sel} of {len(g['means'])} Gaussians selected (level {levels[sel.level[0]]}), peak 2D "
              f"relevancy {peak:.3f} at level {levels[level]} in {names[v]}; results in {out}")
