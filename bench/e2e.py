"""End to end: wall time and peak GPU memory of the real `stage1` and `stage2` stages on a LERF-sized scene.

The scene is the synthetic generator's `SynthConfig.lerf_large()` (200 views at 988x731, 12 objects, 300k sparse
points), written once into bench/out/e2e/ and reused while its config is unchanged (it takes minutes to ray-cast).
The stages run in-process exactly as `opengaff STAGE` runs them (stores, checkpoints, PLY export included), from a
params file that is the repo's params.yaml with one extra profile: the paper's stage-1/stage-2 settings and the
oracle segment/embed backends (the preprocessing is timed separately in bench/preprocess.py). Preprocessing
(import, segment, embed, pca, codebook) runs first and is reported but not a target. Stage checkpoints are cleared
before each timed stage so nothing resumes.

    python -m bench.e2e             # GPU: the LERF-sized scene, paper settings
    python -m bench.e2e --smoke     # CPU: a tiny scene and a few iterations
"""

from __future__ import annotations

import importlib
import json
import os
import shutil
import sys
from dataclasses import asdict
from pathlib import Path

if __package__ in (None, ""):  # `python bench/e2e.py` as well as `python -m bench.e2e`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch
import yaml

from bench.common import ROOT, Report, parser, peak_memory, setup, wall
from pipeline.synth import SynthConfig, write_lerf_scene
from pipeline.synth.config import config_record

PREP = ("import_scene", "segment", "embed", "pca", "codebook")
TARGETS = {"stage1": "<= 6 min", "stage2": "<= 60 s", "total": "<= 7 min", "peak": "<= 8 GB"}

SMOKE_PROFILE = {
    "codebook": {"k_min": 2, "k_max": 4, "n_init": 1, "max_iter": 10},
    "stage1": {"schedule": {"iterations": 12, "feature_start": 6, "log_every": 4, "ckpt_every": 0},
               "densify": {"refine_stop_iter": 6, "refine_start_iter": 2, "refine_every": 2, "reset_every": 100000},
               "appearance": {"sh_degree": 1, "sh_degree_interval": 4}},
    "stage2": {"iterations": 20, "n_pixels": 256, "pool_per_view": 512, "log_every": 10, "ckpt_every": 10},
}


def synth_config(smoke: bool, seed: int, n_views: int | None) -> SynthConfig:
    if smoke:
        return SynthConfig(n_views=n_views or 6, width=48, height=36, n_points=400, eval_frames=(2,), seed=seed)
    over = {"n_views": n_views, "eval_frames": (1,)} if n_views else {}
    return SynthConfig.lerf_large(seed=seed, **over)


def ensure_scene(scene_dir: Path, cfg: SynthConfig, device: torch.device) -> float | None:
    """Generate the scene unless scene.json says it was made with this config; -> seconds spent (None: cached)."""
    meta = scene_dir / "scene.json"
    want = config_record(cfg)
    if meta.is_file() and json.loads(meta.read_text()).get("config") == want:
        return None
    with wall(device) as w:
        write_lerf_scene(scene_dir, cfg, workers=os.cpu_count() or 1)
    return w["s"]


def write_params(root: Path, scene: str, device: torch.device, smoke: bool) -> Path:
    """The repo's params.yaml plus profile `bench` (paper settings, oracle backends) for this one scene."""
    doc = yaml.safe_load((ROOT / "params.yaml").read_text())
    profile = {ns: {} for ns in doc["profiles"]["paper"]}
    profile["base"] = {"device": str(device)}
    profile["segment"] = {"backend": "oracle"}
    profile["embed"] = {"backend": "oracle", "oracle_noise": 0.3}
    if smoke:
        profile.update(SMOKE_PROFILE)
    doc["scenes"] = {scene: "bench"}
    doc["profiles"] = {"bench": profile}
    path = root / "params.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def run_stage(module: str, scene: str, params: Path, root: Path, device: torch.device) -> tuple[float, float | None]:
    """One stage, in-process as the CLI runs it -> (wall seconds, peak GPU GB or None)."""
    from pipeline.core.context import make_context

    mod = importlib.import_module(f"stages.{module}")
    ctx = make_context(mod.NAME, tuple(mod.NAMESPACES), scene, None, params, root)
    shutil.rmtree(ctx.paths.checkpoints(mod.NAME), ignore_errors=True)  # never time a resumed run
    with peak_memory(device) as mem, wall(device) as w:
        mod.run(ctx)
    return w["s"], mem["gb"]


def prepare(root: Path, smoke: bool, seed: int, n_views: int | None, device: torch.device,
            reuse: bool = False) -> tuple[str, Path, dict]:
    """Scene + params + preprocessing stores -> (scene name, params path, {step: seconds}).

    reuse=True keeps the preprocessing stores of an earlier run with the same scene config and params file
    (prep.json records them), so a machine that can run only ~10 minutes per command can prepare in one
    command and time the stages in the next; reused steps report None."""
    scene = "smoke" if smoke else "lerf_large"
    cfg = synth_config(smoke, seed, n_views)
    times = {"synth_s": ensure_scene(root / "data" / "scenes" / scene, cfg, device)}
    params = write_params(root, scene, device, smoke)
    stamp = {"synth": json.loads(json.dumps(asdict(cfg))), "params": params.read_text()}
    done = root / "prep.json"
    if reuse and times["synth_s"] is None and done.is_file() and json.loads(done.read_text()) == stamp:
        times.update({f"{m}_s": None for m in PREP})
    else:
        done.unlink(missing_ok=True)
        for m in PREP:
            times[f"{m}_s"] = run_stage(m, scene, params, root, device)[0]
        done.write_text(json.dumps(stamp))
    return scene, params, {"synth": asdict(cfg), "times": times}


def main(argv: list[str] | None = None) -> dict:
    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("--root", type=Path, default=None, help="where the scene and its stores live "
                   "(default bench/out/e2e, or bench/out/e2e_smoke)")
    p.add_argument("--views", type=int, default=None, help="override the scene's view count (default 200)")
    p.add_argument("--stages", default="stage1,stage2", help="timed stages, in order (stage1,stage2[,query]); "
                   "'' only prepares")
    p.add_argument("--reuse-prep", action="store_true", help="keep the preprocessing stores of an earlier run "
                   "with the same scene and params (see prepare)")
    args = p.parse_args(argv)
    device = setup(args)
    root = (args.root or ROOT / "bench" / "out" / ("e2e_smoke" if args.smoke else "e2e")).resolve()
    scene, params, prep = prepare(root, args.smoke, args.seed, args.views, device, args.reuse_prep)
    stages = [s.strip() for s in args.stages.split(",") if s.strip()]
    rep = Report("e2e", device, list(argv if argv is not None else sys.argv[1:]),
                 {"smoke": args.smoke, "root": str(root), "scene": scene, "params": str(params), "stages": stages,
                  **prep})
    total, peak = 0.0, 0.0
    for s in stages:
        secs, gb = run_stage(s, scene, params, root, device)
        total += secs
        peak = max(peak, gb or 0.0)
        rep.add(f"{s}_wall_s", f"{s} wall time", secs, "s", TARGETS.get(s, ""))
        rep.add(f"{s}_peak_gb", f"{s} peak GPU memory", gb, "GB", TARGETS["peak"])
    for k, secs in prep["times"].items():  # reused steps (None) were timed by the run that made them
        if secs is not None:
            rep.add(f"prep_{k}", f"preprocessing: {k[:-2]} wall time (not a target)", secs, "s")
    if len(stages) > 1:
        rep.add("total_wall_s", " + ".join(stages) + " wall time", total, "s", TARGETS["total"])
        rep.add("peak_gb", "peak GPU memory over the stages", peak if device.type == "cuda" else None, "GB",
                TARGETS["peak"])
    return rep.finish(args.out)


if __name__ == "__main__":
    main()
