"""Segment every view into multi-level masks (SAM s/m/l/default with LangSplat's NMS, or the oracle) -> masks.zarr."""

from __future__ import annotations

from pipeline.core.context import StageContext
from pipeline.core.progress import log
from pipeline.core.resume import ItemCheckpoints, files_digest
from pipeline.core.schemas import MASKS, VIEWS
from pipeline.core.store import StoreWriter, open_store
from pipeline.preprocess.segmentation import (
    SEGMENT_BACKENDS,
    SegmentConfig,
    make_segmenter,
    segment_views,
    segmenter_inputs,
)

NAME = "segment"
NAMESPACES = ("segment",)


def run(ctx: StageContext) -> None:
    cfg = ctx.get("segment", SegmentConfig)
    views = open_store(ctx.paths.store("views"), VIEWS)
    names = views.names("names")
    images = views.array("images")
    V, H, W = len(names), views.sizes["H"], views.sizes["W"]
    params = ctx.resolved(segment=cfg)
    segmenter = make_segmenter(cfg, ctx.paths.scene_dir, ctx.device)
    inputs = {"views": views.content_hash(), "scene": files_digest(*segmenter_inputs(cfg, ctx.paths.scene_dir))}
    ckpt = ItemCheckpoints(ctx.paths.checkpoints(NAME), {"params": params, **inputs}, label=NAME)
    with StoreWriter(ctx.paths.store("masks"), MASKS, stage=NAME, params=params,
                     attrs={"scene": ctx.paths.scene, "levels": list(cfg.levels), "backend": cfg.backend}) as w:
        seg = w.create("seg", (V, len(cfg.levels), H, W), "int32")

        def write_seg(v, s):
            seg[v] = s

        r = segment_views(images, names, cfg, segmenter, ckpt, write_seg)
        for k in ("offsets", "counts", "boxes", "scores", "view", "level", "mask", "bits", "bit_offset", "crop"):
            w.write(k, getattr(r, k))
        if SEGMENT_BACKENDS[cfg.backend].object_ids:
            w.write("object", r.object)
    ckpt.clear()
    log(f"[segment] {len(r.view)} masks over {V} views x {len(cfg.levels)} levels ({r.work_done} views segmented "
        f"now, {V - r.work_done} from checkpoints)")
