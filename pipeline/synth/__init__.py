"""Synthetic demo scenes: analytic shapes ray-cast in numpy, written in the LERF-OVS or ScanNet layout.

    from pipeline.synth import SynthConfig, write_lerf_scene
    write_lerf_scene(Path("data/scenes/synth"), SynthConfig())          # small: 24 views 160x120, ~3000 points
    write_lerf_scene(Path("data/scenes/synth_big"), SynthConfig.lerf_large())
    write_scannet_scene(Path("data/scenes/synth0000_00"), SynthConfig.scannet_small())
"""

from __future__ import annotations

from pathlib import Path

from pipeline.synth.config import SynthConfig
from pipeline.synth.geometry import Material, Primitive, SceneGeometry
from pipeline.synth.lerf import SynthSummary, lerf_cameras, write_lerf_scene
from pipeline.synth.render import SynthCamera, cast, render_view
from pipeline.synth.scannet import write_scannet_scene
from pipeline.synth.scenes import build_scene

__all__ = ["SynthConfig", "SynthSummary", "SynthCamera", "SceneGeometry", "Primitive", "Material", "build_scene",
           "lerf_cameras", "render_view", "cast", "write_lerf_scene", "write_scannet_scene", "write_scene"]


def write_scene(out_dir: Path, cfg: SynthConfig) -> SynthSummary:
    """Dispatch on cfg.kind ("lerf" | "scannet")."""
    cfg.validate()
    if cfg.kind == "scannet":
        return write_scannet_scene(out_dir, cfg)
    return write_lerf_scene(out_dir, cfg)
