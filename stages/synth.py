"""Generate a synthetic scene (analytic shapes on a textured table) under data/scenes/<scene>."""

from __future__ import annotations

from pipeline.core.context import StageContext
from pipeline.core.progress import log
from pipeline.synth import SynthConfig, write_scene

NAME = "synth"
NAMESPACES = ("synth.<scene>",)


def run(ctx: StageContext) -> None:
    cfg = ctx.get("synth.<scene>", SynthConfig)
    summary = write_scene(ctx.paths.scene_dir, cfg)
    log(f"[synth] {ctx.paths.scene_dir}: {summary}")
