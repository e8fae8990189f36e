"""`opengaff view SCENE`: the trained scene in the browser (viser), queried with free text. Logic: pipeline/query/viewer.py."""

from __future__ import annotations

from pipeline.core.context import StageContext
from pipeline.preprocess.embedding import EmbedConfig
from pipeline.query.answer import QueryConfig
from pipeline.query.viewer import ViewError, check_port, load_scene, serve

NAME = "view"
NAMESPACES = ("query", "embed")


def view(ctx: StageContext, host: str, port: int) -> None:
    """Check the port and the scene, load the trained models, serve until Ctrl-C."""
    if not ctx.paths.scene_dir.is_dir() and not ctx.paths.artifacts.is_dir():
        raise ViewError(f"{ctx.paths.scene_dir}: scene not found")
    try:
        import viser  # noqa: F401
    except ImportError:
        raise ViewError("viser is not installed: pip install -e '.[viewer]' (./setup.sh does)") from None
    check_port(host, port)  # before minutes of loading, not after
    scene = load_scene(ctx.paths, ctx.get("query", QueryConfig), ctx.get("embed", EmbedConfig), ctx.base.seed,
                       ctx.device)
    serve(scene, host, port, ctx.paths.scene)
