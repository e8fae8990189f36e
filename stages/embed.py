"""One unit language feature per mask (OpenCLIP on LangSplat crops, or the oracle) -> features.zarr."""

from __future__ import annotations

from pipeline.core.context import StageContext
from pipeline.core.progress import log
from pipeline.core.resume import ItemCheckpoints, files_digest
from pipeline.core.schemas import FEATURES, MASKS, VIEWS
from pipeline.core.store import open_store, write_store
from pipeline.preprocess.embedding import EmbedConfig, embed_views, embedder_inputs, make_mask_embedder

NAME = "embed"
NAMESPACES = ("embed",)


def run(ctx: StageContext) -> None:
    cfg = ctx.get("embed", EmbedConfig)
    views = open_store(ctx.paths.store("views"), VIEWS)
    masks = open_store(ctx.paths.store("masks"), MASKS)
    params = ctx.resolved(embed=cfg)
    embedder = make_mask_embedder(cfg, ctx.paths.scene_dir, ctx.base.seed, ctx.device)
    dim = int(embedder.dim)
    inputs = {"views": views.content_hash(), "masks": masks.content_hash(),
              "scene": files_digest(*embedder_inputs(cfg, ctx.paths.scene_dir))}
    ckpt = ItemCheckpoints(ctx.paths.checkpoints(NAME), {"params": params, **inputs}, label=NAME)
    feats, done = embed_views(views.array("images"), masks, embedder, ckpt, dim)
    write_store(ctx.paths.store("features"), FEATURES,
                {"features": feats, "view": masks["view"], "level": masks["level"], "mask": masks["mask"]},
                stage=NAME, params=params, attrs={"scene": ctx.paths.scene, "levels": masks.attrs["levels"],
                                                  "backend": cfg.backend})
    ckpt.clear()
    log(f"[embed] {feats.shape[0]} features of dim {dim} ({done} views embedded now)")
