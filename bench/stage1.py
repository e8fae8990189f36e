"""Stage 1 ms/iteration: with the feature field vs appearance only vs plain gsplat 3DGS, same scene, same run.

One Stage1Trainer over N random Gaussians in the frusta of the LERF-sized camera ring (988x731, SH degree 3,
one view per step, the trainer's own init for scenes without sparse points). Densification is off so every mode
sees the same N: steps [0, F) are the appearance-only phase, steps [F, 2F) the joint phase (field + semantic
rasterization + L_LD) as `field.visible_only: auto` runs it on this device, steps [2F, 3F) the joint phase with
the other choice (auto = the MLP on visible Gaussians on CPU, on every Gaussian on CUDA). The baseline is a
minimal 3DGS loop on the same Gaussians: gsplat.rasterization (on CPU: our torch backend), the same
0.8 L1 + 0.2 D-SSIM loss, backward, one fused Adam per tensor.
Overhead = joint / plain. `--full` also times a full stage-1 run (30k iterations, densification) through
bench/e2e's LERF-sized scene.

    python -m bench.stage1 [--gaussians 1000000] [--full]
    python -m bench.stage1 --smoke
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import torch

from bench.common import Report, lerf_cameras_np, parser, peak_memory, profile_fn, profile_table, setup, time_fn
from pipeline.models.gaussians import GAUSSIAN_KEYS
from pipeline.train.losses import photometric_loss
from pipeline.train.stage1 import Stage1Config, Stage1Data, Stage1Trainer
from pipeline.train.stage1_config import AppearanceConfig, DensifyConfig, ScheduleConfig

TARGET_OVERHEAD, TARGET_FULL, TARGET_PEAK = "<= 1.2x", "<= 6 min (360 s)", "<= 8 GB"


def synthetic_data(n_views: int, width: int, height: int, levels: int, d: int, seed: int) -> Stage1Data:
    """Random images and blocky LD supervision (per level a grid of masks, coarser per level, a border unmasked)."""
    rng = np.random.default_rng(seed)
    K, w2c = lerf_cameras_np(n_views, width, height, seed)
    images = rng.integers(0, 256, (n_views, height, width, 3), dtype=np.uint8)
    ld = np.full((n_views, levels, height, width), -1, np.int32)
    y, x = np.mgrid[0:height, 0:width]
    rows = 0
    for v in range(n_views):
        for li in range(levels):
            g = 8 >> li  # 8x8, 4x4, 2x2 masks
            cell = (y * g // height) * g + (x * g // width)  # [H, W]
            ld[v, li] = rows + cell
            ld[v, li, : height // 10] = -1
            rows += g * g
    codes = rng.standard_normal((rows, d)).astype(np.float32)
    empty = np.zeros((0, 3), np.float32)
    return Stage1Data(images, K, w2c, np.arange(n_views), np.zeros(0, np.int64), empty, empty.astype(np.uint8), ld,
                      codes)


class PlainLoop:
    """Minimal 3DGS step on the trainer's initial Gaussians: render, L_pho, backward, Adam on every tensor."""

    def __init__(self, init: dict[str, torch.Tensor], tr: Stage1Trainer):
        dev = tr.device
        self.p = {k: init[k].to(dev).requires_grad_(True) for k in GAUSSIAN_KEYS if k != "sem_opacities"}
        self.opts = [torch.optim.Adam([t], lr=1e-3, eps=1e-15, fused=dev.type == "cuda") for t in self.p.values()]
        self.images, self.Ks, self.w2c, self.schedule = tr.images, tr.Ks, tr.w2c, tr.schedule  # shared, not copied
        a = tr.cfg.appearance
        self.W, self.H, self.sh_degree, self.ssim_lambda = tr.W, tr.H, a.sh_degree, a.ssim_lambda
        self.step = 0
        if dev.type == "cuda":
            from gsplat import rasterization

            self.raster = lambda *a, **k: rasterization(*a, packed=False, **k)
        else:
            from pipeline.render import rasterize

            self.raster = lambda *a, **k: rasterize(*a, backend="torch", **k)

    def __call__(self) -> None:
        p = self.p
        cams = self.schedule[self.step % len(self.schedule)]  # [1] the trainer's view order
        self.step += 1
        gt = self.images[cams].float() / 255.0  # [1, H, W, 3]
        img, _, _ = self.raster(p["means"], p["quats"], torch.exp(p["scales"]), torch.sigmoid(p["opacities"]),
                                torch.cat([p["sh0"], p["shN"]], 1), self.w2c[cams], self.Ks[cams], self.W, self.H,
                                sh_degree=self.sh_degree)  # [1, H, W, 3]
        photometric_loss(img, gt, self.ssim_lambda).backward()
        for o in self.opts:
            o.step()
            o.zero_grad(set_to_none=True)


def main(argv: list[str] | None = None) -> dict:
    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("--gaussians", type=int, default=None, help="N (default 1,000,000; smoke 1,500)")
    p.add_argument("--size", default=None, help="WxH (default 988x731; smoke 48x36)")
    p.add_argument("--views", type=int, default=None, help="training views (default 16; smoke 3)")
    p.add_argument("--iters", type=int, default=None, help="timed steps per repeat (default 50; smoke 2)")
    p.add_argument("--full", action="store_true", help="also time a full stage-1 run on bench/e2e's scene")
    p.add_argument("--profile", type=int, default=None, metavar="STEPS",
                   help="profile STEPS joint and STEPS plain steps (torch.profiler; default 5 on CUDA, 0 on CPU)")
    args = p.parse_args(argv)
    dev = setup(args)
    n = args.gaussians or (1500 if args.smoke else 1_000_000)
    W, H = (int(v) for v in (args.size or ("48x36" if args.smoke else "988x731")).split("x"))
    views = args.views or (3 if args.smoke else 16)
    iters = args.iters or (2 if args.smoke else 50)
    warmup, repeats = (1, 2) if args.smoke else (10, 3)
    n_prof = args.profile if args.profile is not None else (5 if dev.type == "cuda" and not args.smoke else 0)
    phase = warmup + repeats * iters
    cfg = Stage1Config(
        schedule=ScheduleConfig(iterations=3 * phase + (n_prof + 1 if n_prof else 0), feature_start=phase,
                                log_every=10**9, ckpt_every=0),
        appearance=AppearanceConfig(sh_degree=3, sh_degree_interval=1, random_init_points=n),
        densify=DensifyConfig(refine_stop_iter=0)).checked()
    data = synthetic_data(views, W, H, len(cfg.field.levels), cfg.field.ld_dim, args.seed)
    with torch.random.fork_rng(devices=[dev] if dev.type == "cuda" else []):
        torch.manual_seed(args.seed)
        tr = Stage1Trainer(data, cfg, dev, seed=args.seed)
    rep = Report("stage1", dev, list(argv if argv is not None else sys.argv[1:]),
                 {"smoke": args.smoke, "gaussians": n, "width": W, "height": H, "views": views, "sh_degree": 3,
                  "batch_size": cfg.schedule.batch_size, "field_bf16": cfg.field.bf16 and dev.type == "cuda",
                  "warmup": warmup, "iters": iters, "repeats": repeats, "densification": False})
    init = {k: v.detach().cpu().clone() for k, v in tr.params.items()}  # the plain loop starts from the same scene
    step = iter(range(cfg.schedule.iterations))
    modes = {}
    default = "always" if dev.type == "cpu" else "never"  # what field.visible_only: auto does on this device
    other = {"always": "never", "never": "always"}[default]
    vis = {"appearance": default, "joint": default, "joint_alt": other}
    for key in ("appearance", "joint", "joint_alt"):  # steps [0, phase), [phase, 2 phase), [2 phase, 3 phase)
        tr.cfg = dataclasses.replace(cfg, field=dataclasses.replace(cfg.field, visible_only=vis[key]))
        with peak_memory(dev) as mem:
            t = time_fn(lambda: tr.train_step(next(step)), dev, warmup=warmup, iters=iters, repeats=repeats)
        modes[key] = (t, mem["gb"])
    tr.cfg = cfg
    profiles = {}
    if n_prof:  # the joint phase goes on past the timed steps, same N, same views
        profiles["joint"] = profile_fn(lambda: tr.train_step(next(step)), dev, steps=n_prof)
    plain = PlainLoop(init, tr)
    del tr  # its optimizer states, field and LD maps are not part of the baseline's memory
    with peak_memory(dev) as mem:
        t = time_fn(plain, dev, warmup=warmup, iters=iters, repeats=repeats)
    modes["plain"] = (t, mem["gb"])
    if n_prof:
        profiles["plain"] = profile_fn(plain, dev, steps=n_prof)
    field_on = {"always": "on the Gaussians the view can draw", "never": "on every Gaussian"}
    names = {"plain": "plain 3DGS step (" + ("gsplat" if dev.type == "cuda" else "torch backend") + ")",
             "appearance": "stage 1, appearance-only phase",
             "joint": f"stage 1, with the feature field (default here: MLP {field_on[default]})",
             "joint_alt": f"stage 1, with the feature field, MLP {field_on[other]} (field.visible_only: {other})"}
    plain_ms = modes["plain"][0].median
    for key in ("plain", "appearance", "joint", "joint_alt"):
        t, gb = modes[key]
        rep.add(f"{key}_ms", f"{names[key]}: ms/iteration", t.median, "ms", extra=t.as_dict())
        rep.add(f"{key}_peak_gb", f"{names[key]}: peak GPU memory", gb, "GB", TARGET_PEAK)
    rep.add("overhead_joint", "feature-field overhead (joint / plain)", modes["joint"][0].median / plain_ms, "x",
            TARGET_OVERHEAD)
    rep.add("overhead_joint_alt", f"overhead with the field MLP {field_on[other]}",
            modes["joint_alt"][0].median / plain_ms, "x")
    rep.add("overhead_appearance", "appearance phase / plain", modes["appearance"][0].median / plain_ms, "x")
    if profiles:
        rep.config["profiles"] = profiles
        for key, prof in profiles.items():
            print(profile_table(f"profile, {names[key]}", prof), end="\n\n")
    if args.full:
        from bench import e2e

        root = e2e.ROOT / "bench" / "out" / ("e2e_smoke" if args.smoke else "e2e")
        scene, params, prep = e2e.prepare(root, args.smoke, args.seed, None, dev)
        secs, gb = e2e.run_stage("stage1", scene, params, root, dev)
        rep.config["full"] = {"root": str(root), "params": str(params), **prep}
        what = "smoke scene and settings" if args.smoke else "LERF-sized scene, paper settings"
        rep.add("full_wall_s", f"full stage 1 ({what})", secs, "s", TARGET_FULL)
        rep.add("full_peak_gb", "full stage 1: peak GPU memory", gb, "GB", TARGET_PEAK)
    return rep.finish(args.out)


if __name__ == "__main__":
    main()
