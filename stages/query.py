"""Answer every eval frame's label categories in 2D (relevancy maps) and 3D (selected Gaussians), and classify
the ground-truth points -> query.zarr."""

from __future__ import annotations

import numpy as np

from pipeline.core.context import StageContext
from pipeline.core.errors import InputError
from pipeline.core.progress import log
from pipeline.core.schemas import QUERY, STAGE1, VIEWS
from pipeline.core.store import StoreWriter, open_store
from pipeline.metrics.classes import scannet_classes, scene_classes
from pipeline.models.trained import load_decoders, load_stage1
from pipeline.preprocess.embedding import EMBED_BACKENDS, EmbedConfig, make_text_encoder
from pipeline.query.answer import (
    QueryConfig,
    SceneQuerier,
    absent_in_scene,
    answer_frames,
    ask_absent,
    classify_points,
    match_frames,
    oracle_ceiling,
)
from pipeline.scene.lerf import read_objects

NAME = "query"
NAMESPACES = ("query", "embed")


def run(ctx: StageContext) -> None:
    cfg = ctx.get("query", QueryConfig)
    embed = ctx.get("embed", EmbedConfig)
    device = ctx.device
    views = open_store(ctx.paths.store("views"), VIEWS)
    s1 = open_store(ctx.paths.store("stage1"), STAGE1)
    frozen = s1.attrs["params"]["stage1"].get("appearance", {}).get("frozen_points")  # Gaussian i = point i
    if not isinstance(frozen, bool):  # a store of the flat stage1 params (before the groups)
        raise InputError(f"{s1.path}: its params lack stage1.appearance.frozen_points (an older layout); rerun stage1")
    model = load_stage1(ctx.paths.store("stage1"), device)
    levels, decoders, _ = load_decoders(ctx.paths.store("stage2"), device)
    text = make_text_encoder(embed, ctx.base.seed, device)
    names = views.names("names")
    objects = ctx.paths.scene_dir / "oracle" / "objects.json"
    known = set(read_objects(ctx.paths.scene_dir).values()) if objects.is_file() else None
    H, W = views.sizes["H"], views.sizes["W"]
    frames = match_frames(ctx.paths.scene_dir / "label", names, known, (H, W))
    ceiling = None
    if EMBED_BACKENDS[embed.backend].ceiling and (ctx.paths.scene_dir / "oracle" / "masks").is_dir() and frames:
        ceiling = oracle_ceiling(model, views, ctx.paths.scene_dir, frames, text, device)
    sq = SceneQuerier(model, decoders, text, cfg, device)  # m_i and the kNN once, for every query below
    answers = answer_frames(sq, frames, views["K"], views["w2c"], (H, W), ceiling)
    scene_names = set(read_objects(ctx.paths.scene_dir).values()) if objects.is_file() else set()
    scene_names |= {c.category for fr in frames for c in fr.labels.categories}
    absent = ask_absent(sq, absent_in_scene(cfg.absent_phrases, scene_names))
    lists = []
    if "point_labels" in views:
        if views.attrs["kind"] == "scannet":
            lists = [scannet_classes(n) for n in (19, 15, 10)]
        else:
            objs = read_objects(ctx.paths.scene_dir)
            lists = [scene_classes(sorted(objs.items()))]
    results = [classify_points(model, decoders, levels, text, cl, views["points_xyz"], cfg, frozen, device)
               for cl in lists]
    preds = [p for p, _ in results]
    ignore = results[0][1] if results else None  # the same opacity filter for every class list
    Hl, Wl = (frames[0].labels.height, frames[0].labels.width) if frames else (H, W)
    cat = lambda xs, shape, dt: np.concatenate(xs) if xs else np.zeros(shape, dt)  # noqa: E731
    pair_frame = [np.full(len(a.categories), i, np.int32) for i, a in enumerate(answers)]
    boxes, box_pair, q0 = [], [], 0
    for fr in frames:
        for c in fr.labels.categories:
            boxes.append(np.asarray(c.boxes, np.float32).reshape(-1, 4))
            box_pair.append(np.full(len(boxes[-1]), q0, np.int32))
            q0 += 1
    with StoreWriter(ctx.paths.store("query"), QUERY, stage=NAME, params=ctx.resolved(query=cfg, embed=embed),
                     attrs={"scene": ctx.paths.scene, "levels": levels,
                            "class_lists": [{"name": c.name, "ids": list(c.ids), "names": list(c.names)}
                                            for c in lists]}) as w:
        w.write("frames", [fr.labels.stem for fr in frames])
        w.write("frame_view", np.array([fr.view for fr in frames], np.int32))
        w.write("rgb", cat([a.rgb[None] for a in answers], (0, Hl, Wl, 3), np.uint8))
        w.write("pair_frame", cat(pair_frame, (0,), np.int32))
        w.write("pair_category", [c for a in answers for c in a.categories])
        w.write("relevancy", cat([a.relevancy for a in answers], (0, len(levels), Hl, Wl), np.float32))
        if ceiling is not None:
            w.write("ceiling_relevancy", cat([a.ceiling_relevancy for a in answers], (0, 1, Hl, Wl), np.float32))
            w.write("ceiling_pred3d", cat([a.ceiling_pred3d for a in answers], (0, Hl, Wl), bool))
        w.write("gt", cat([a.gt for a in answers], (0, Hl, Wl), bool))
        w.write("pred3d", cat([a.pred3d for a in answers], (0, Hl, Wl), bool))
        for k, dt in (("n_selected", np.int32), ("level3d", np.int32), ("max_rel3d", np.float32), ("matched", bool)):
            w.write(k, cat([getattr(a, k) for a in answers], (0,), dt))
        w.write("absent_phrases", absent.phrases)
        w.write("absent_selected", absent.n_selected)
        w.write("absent_matched", absent.matched)
        w.write("absent_max_rel", absent.max_relevancy)
        w.write("boxes", cat(boxes, (0, 4), np.float32))
        w.write("box_pair", cat(box_pair, (0,), np.int32))
        if lists:
            w.write("point_xyz", views["points_xyz"])
            w.write("point_gt", np.where(ignore, 0, views["point_labels"]).astype(np.int32))
            w.write("point_pred", np.stack(preds).astype(np.int32))
    log(f"[query] {sum(len(a.categories) for a in answers)} (frame, category) pairs over {len(frames)} frames; "
        f"{len(lists)} point class list(s)")
