"""Real-scene PSNR: stage-1 appearance beside a plain gsplat 3DGS loop, same views, same iterations, one run.

A COLMAP scene (images/ + sparse/0, distorted cameras are undistorted by the import) is imported as `opengaff
import` does; every `--holdout`-th view (3DGS's llffhold 8) is held out. Both runs start from the same Gaussians
(the stage-1 initialisation from the sparse points) and see the same view order:
- stage 1, appearance only (`feature_start = iterations`): Stage1Trainer with its densification (Stage1Strategy,
  the 3DGS opacity reset restored) and its learning rates;
- plain 3DGS: gsplat.rasterization and gsplat's DefaultStrategy as shipped, gsplat simple_trainer's learning
  rates, 0.8 L1 + 0.2 D-SSIM, one Adam per tensor (on CPU the torch rasterizer stands in for gsplat's CUDA one).
Both are scored by the same renderer on the held-out views (mean per-view PSNR and SSIM).

    python -m bench.real_psnr --scene data/scenes/NAME [--iterations 7000] [--max-side 1000]
    python -m bench.real_psnr --smoke   # CPU, a tiny generated scene, a few iterations: the code path only
"""

from __future__ import annotations

import dataclasses
import shutil
import sys
import tempfile
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import torch

from bench.common import Report, parser, setup, sync
from pipeline.models.gaussians import GAUSSIAN_KEYS
from pipeline.scene.lerf import ImportConfig, import_lerf_scene
from pipeline.train.losses import photometric_loss
from pipeline.core.params import to_dict
from pipeline.train.stage1 import Stage1Config, Stage1Data, Stage1Trainer
from pipeline.train.stage1_config import AppearanceConfig, DensifyConfig, FieldConfig, ScheduleConfig
from pipeline.train.stage1_eval import evaluate_views


def smoke_scene(root: Path) -> Path:
    """A tiny generated LERF-layout scene (a COLMAP model and images) for --smoke: the code path, not a figure."""
    from pipeline.synth import SynthConfig, write_lerf_scene

    write_lerf_scene(root / "smoke", SynthConfig(n_views=10, width=64, height=48, n_points=800).validate())
    return root / "smoke"


def stage1_data(views) -> Stage1Data:
    """Appearance only: no masks (every LD index -1, no codes), one level."""
    V, H, W = views.images.shape[:3]
    ev = np.flatnonzero(views.eval)
    return Stage1Data(images=views.images, K=views.K, w2c=views.w2c, train_idx=np.flatnonzero(views.train),
                      eval_idx=ev, points_xyz=views.points_xyz, points_rgb=views.points_rgb,
                      ld_index=np.full((V, 1, H, W), -1, np.int32), codes=np.zeros((0, 16), np.float32))


class PlainGsplat:
    """The baseline: gsplat's own 3DGS recipe on the trainer's initial Gaussians and view schedule."""

    def __init__(self, init: dict[str, torch.Tensor], tr: Stage1Trainer, cfg: Stage1Config):
        from gsplat.strategy import DefaultStrategy

        dev = tr.device
        self.p = torch.nn.ParameterDict({k: torch.nn.Parameter(init[k].to(dev).clone()) for k in GAUSSIAN_KEYS
                                         if k != "sem_opacities"})
        lrs = {"means": 1.6e-4 * tr.scene_scale, "scales": 5e-3, "quats": 1e-3, "opacities": 5e-2, "sh0": 2.5e-3,
               "shN": 2.5e-3 / 20}  # gsplat examples/simple_trainer.py
        self.opts = {k: torch.optim.Adam([{"params": [self.p[k]], "lr": lrs[k], "name": k}], eps=1e-15,
                                         fused=dev.type == "cuda") for k in self.p}
        gamma = 0.01 ** (1.0 / cfg.schedule.iterations)
        self.sched = torch.optim.lr_scheduler.ExponentialLR(self.opts["means"], gamma=gamma)
        # gsplat's own strategy with stage 1's densify settings (DefaultStrategy's names; gsplat's opacity reset)
        dens = {k: v for k, v in dataclasses.asdict(cfg.densify).items() if k != "fix_opacity_reset"}
        self.strategy = DefaultStrategy(**dens, verbose=False)
        self.strategy.check_sanity(self.p, self.opts)
        self.state = self.strategy.initialize_state(scene_scale=tr.scene_scale)
        self.tr, self.cfg = tr, cfg
        if dev.type == "cuda":
            from gsplat import rasterization

            self.raster = lambda *a, **k: rasterization(*a, packed=False, **k)
        else:
            from pipeline.render import rasterize

            self.raster = lambda *a, **k: rasterize(*a, backend="torch", **k)

    def step(self, step: int) -> None:
        p, tr = self.p, self.tr
        cams = tr.schedule[step]  # [B] the same views as stage 1 at this step
        gt = tr.images[cams].float() / 255.0  # [B, H, W, 3]
        a = self.cfg.appearance
        sh = min(step // a.sh_degree_interval, a.sh_degree)
        img, _, info = self.raster(p["means"], p["quats"], torch.exp(p["scales"]), torch.sigmoid(p["opacities"]),
                                   torch.cat([p["sh0"], p["shN"]], 1), tr.w2c[cams], tr.Ks[cams], tr.W, tr.H,
                                   sh_degree=sh)  # [B, H, W, 3]
        self.strategy.step_pre_backward(p, self.opts, self.state, step, info)
        photometric_loss(img, gt, a.ssim_lambda).backward()
        for o in self.opts.values():
            o.step()
            o.zero_grad(set_to_none=True)
        self.sched.step()
        self.strategy.step_post_backward(p, self.opts, self.state, step, info, packed=False)


def score(tr: Stage1Trainer, gaussians) -> dict[str, float]:
    """Held-out PSNR/SSIM of `gaussians`, rendered by the same code for both runs."""
    with torch.no_grad():
        return evaluate_views(gaussians, tr.field, tr.images, tr.Ks, tr.w2c, tr.ld_index, tr.codes, tr.eval_idx,
                              tr.cfg.field.levels)


def main(argv: list[str] | None = None) -> dict:
    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("--scene", type=Path, default=None, help="COLMAP scene folder (images/ + sparse/0)")
    p.add_argument("--iterations", type=int, default=None, help="per run (default 7000; smoke 30)")
    p.add_argument("--holdout", type=int, default=8, help="every Nth view held out (3DGS llffhold)")
    p.add_argument("--max-side", type=int, default=None, help="resize the longer side (default 1000; smoke 0)")
    args = p.parse_args(argv)
    dev = setup(args)
    if args.scene is None and not args.smoke:
        raise SystemExit("--scene DIR is required (or --smoke)")
    iters = args.iterations or (30 if args.smoke else 7000)
    work = Path(tempfile.mkdtemp(prefix="real_psnr-"))
    scene = args.scene or smoke_scene(work)
    max_side = args.max_side if args.max_side is not None else (0 if args.smoke else 1000)
    t0 = time.perf_counter()
    views = import_lerf_scene(scene, ImportConfig(holdout_every=args.holdout, max_side=max_side), work / "undist")
    t_import = time.perf_counter() - t0
    # gsplat simple_trainer's schedule (refine from 500 every 100 until 15k, opacity reset every 3000, SH degree up
    # every 1000); the smoke run does not densify (a code-path check, kept light)
    dens = DensifyConfig(refine_stop_iter=0, refine_start_iter=0) if args.smoke else DensifyConfig(
        refine_stop_iter=min(15000, iters), refine_start_iter=500, refine_every=100, reset_every=3000)
    cfg = Stage1Config(
        schedule=ScheduleConfig(iterations=iters, feature_start=iters, eval_every=0, log_every=10**9, ckpt_every=0),
        appearance=AppearanceConfig(sh_degree=3, sh_degree_interval=max(1, iters // 10) if args.smoke else 1000),
        densify=dens, field=FieldConfig(levels=("s",))).checked()
    data = stage1_data(views)
    with torch.random.fork_rng(devices=[dev] if dev.type == "cuda" else []):
        torch.manual_seed(args.seed)
        tr = Stage1Trainer(data, cfg, dev, seed=args.seed)
    init = {k: v.detach().clone() for k, v in tr.params.items()}
    before = score(tr, tr.params)
    rep = Report("real_psnr", dev, list(argv if argv is not None else sys.argv[1:]),
                 {"scene": str(scene), "smoke": args.smoke, "views": len(views.names), "train": int(views.train.sum()),
                  "eval": int(views.eval.sum()), "width": views.width, "height": views.height,
                  "points": len(views.points_xyz), "iterations": iters, "holdout": args.holdout,
                  "stage1": to_dict(cfg)})
    runs = {}
    sync(dev)
    t0 = time.perf_counter()
    for s in range(iters):
        tr.train_step(s)
    sync(dev)
    runs["stage1"] = (time.perf_counter() - t0, score(tr, tr.params), tr.n_gaussians)
    plain = PlainGsplat(init, tr, cfg)
    t0 = time.perf_counter()
    for s in range(iters):
        plain.step(s)
    sync(dev)
    runs["plain"] = (time.perf_counter() - t0, score(tr, plain.p), int(plain.p["means"].shape[0]))
    names = {"stage1": "stage-1 appearance", "plain": "plain gsplat 3DGS"}
    for key, (secs, m, n) in runs.items():
        rep.add(f"psnr_{key}", f"{names[key]}: held-out PSNR", m["psnr"], "dB", extra={"ssim": m["ssim"]})
        rep.add(f"ssim_{key}", f"{names[key]}: held-out SSIM", m["ssim"], "")
        rep.add(f"gaussians_{key}", f"{names[key]}: Gaussians at the end", float(n), "")
        rep.add(f"seconds_{key}", f"{names[key]}: {iters} iterations", secs, "s")
    rep.add("psnr_init", "the shared initial Gaussians: held-out PSNR", before["psnr"], "dB")
    rep.add("psnr_gap", "stage-1 minus plain PSNR", runs["stage1"][1]["psnr"] - runs["plain"][1]["psnr"], "dB")
    rep.add("import_s", "import (with undistortion if any)", t_import, "s")
    shutil.rmtree(work, ignore_errors=True)
    return rep.finish(args.out)


if __name__ == "__main__":
    main()
