"""Import a posed image set (LERF-OVS: images/ + sparse/0 COLMAP model; or ScanNet as OpenGaussian ships it) into views.zarr."""

from __future__ import annotations

from pipeline.core.context import StageContext
from pipeline.core.errors import InputError
from pipeline.core.progress import log
from pipeline.core.schemas import VIEWS
from pipeline.core.store import StoreWriter
from pipeline.scene.lerf import ImportConfig, Views, detect_kind, import_lerf_scene

NAME = "import"
NAMESPACES = ("import",)


def write_views(ctx: StageContext, views: Views, cfg: ImportConfig) -> None:
    with StoreWriter(ctx.paths.store("views"), VIEWS, stage=NAME, params=ctx.resolved(**{"import": cfg}),
                     attrs={"scene": ctx.paths.scene, "kind": views.kind}) as w:
        w.write("names", views.names)
        w.write("images", views.images)
        w.write("K", views.K)
        w.write("w2c", views.w2c)
        w.write("train", views.train)
        w.write("eval", views.eval)
        w.write("points_xyz", views.points_xyz)
        w.write("points_rgb", views.points_rgb)
        if views.point_labels is not None:
            w.write("point_labels", views.point_labels)


def run(ctx: StageContext) -> None:
    cfg = ctx.get("import", ImportConfig)
    scene_dir = ctx.paths.scene_dir
    if not scene_dir.is_dir():
        raise InputError(f"{scene_dir}: scene folder not found (scene '{ctx.paths.scene}' is listed in "
                         f"{ctx.params.path.name} scenes:)")
    kind = cfg.kind if cfg.kind != "auto" else detect_kind(scene_dir)
    if kind == "scannet":
        from pipeline.scene.scannet import import_scannet_scene

        views = import_scannet_scene(scene_dir, cfg)
    else:
        views = import_lerf_scene(scene_dir, cfg, ctx.paths.artifacts / "undistorted")
    write_views(ctx, views, cfg)
    log(f"[import] {len(views.names)} views at {views.width}x{views.height}, {len(views.points_xyz)} points, "
        f"{int(views.train.sum())} train / {int(views.eval.sum())} eval -> {ctx.paths.store('views')}")
