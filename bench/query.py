"""Stage 2 wall time, language-feature render fps at 988x731, and 3D query latency at 1M Gaussians.

- Stage 2: `train_stage2` (3 levels x 10k iterations, 32,768 pixels each, paper settings) on a synthetic pool of
  realistic size: per level 200 views x 65,536 masked pixels (fp16 LD codes) indexing 24,000 unit CLIP features,
  a 64-entry codebook. Content is random: the time does not depend on it.
- 2D: N random Gaussians (the stage-1 init of a scene without points) and a random feature field and codebook
  attention (d 16, 64 codes, d_h 128), one 988x731 view of the LERF-sized camera ring, no grad, one level:
  `render_ld` (field MLP over all N + 16-channel rasterization, as the query stage calls it), then either the
  full unit 512-D map (`language_features`, FoldedAttention, fp16 on CUDA) or the fast relevancy path
  (`relevancy_maps`: scores from the attention weights, no 512-D map) for Q text queries vs the 4 negatives.
- 3D: `gaussian_relevancy` over the cached per-Gaussian codes m_i of 3 levels + `select_gaussians` (the query),
  then `render_selection_mask` of the selection; computing m_i (once per scene) is timed apart.

    python -m bench.query [--gaussians 1000000] [--queries 1]
    python -m bench.query --smoke
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import torch

from bench.common import (
    Report,
    lerf_cameras_np,
    parser,
    peak_memory,
    profile_fn,
    profile_table,
    random_gaussians,
    setup,
    time_fn,
    wall,
)
from pipeline.models.attention import CodebookAttention
from pipeline.models.field import GaussianFeatureField
from pipeline.query.scores import (
    Selection3DConfig,
    gaussian_relevancy,
    knn_indices,
    language_features,
    relevancy_maps,
    render_selection_mask,
    select_gaussians,
)
from pipeline.render.scene import gaussian_ld_features, render_features, render_ld
from pipeline.train.stage2 import Stage2Config, Stage2Data, Stage2Level, train_stage2

D, D_LD, N_CODES, LEVELS = 512, 16, 64, ("s", "m", "l")


def unit(rng: np.random.Generator, n: int, dim: int) -> np.ndarray:
    x = rng.standard_normal((n, dim), dtype=np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def stage2_pool(pixels: int, rows: int, seed: int) -> Stage2Data:
    rng = np.random.default_rng(seed)
    levels = tuple(Stage2Level(name, rng.standard_normal((pixels, D_LD), dtype=np.float32).astype(np.float16),
                               rng.integers(0, rows, pixels, dtype=np.int32)) for name in LEVELS)
    return Stage2Data(levels, unit(rng, rows, D), unit(rng, N_CODES, D))


def main(argv: list[str] | None = None) -> dict:
    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("--gaussians", type=int, default=None, help="N (default 1,000,000; smoke 2,000)")
    p.add_argument("--queries", type=int, default=1, help="text queries answered at once")
    p.add_argument("--size", default=None, help="WxH of the rendered view (default 988x731; smoke 48x36)")
    p.add_argument("--stage2-iterations", type=int, default=None, help="per level (default 10,000; smoke 20)")
    p.add_argument("--iters", type=int, default=None, help="timed calls per repeat (default 50; smoke 2)")
    args = p.parse_args(argv)
    dev = setup(args)
    smoke = args.smoke
    n = args.gaussians or (2000 if smoke else 1_000_000)
    W, H = (int(v) for v in (args.size or ("48x36" if smoke else "988x731")).split("x"))
    pool_views, per_view = (4, 512) if smoke else (200, 65536)
    rows = 240 if smoke else 24_000
    s2 = Stage2Config(iterations=args.stage2_iterations or (20 if smoke else 10_000),
                      log_every=10 if smoke else 100, ckpt_every=10 if smoke else 1000)
    if smoke:
        s2 = replace(s2, n_pixels=256, usage_pixels=1024)
    warm, iters, reps = (1, args.iters or 2, 2) if smoke else (min(10, args.iters or 10), args.iters or 50, 3)
    rep = Report("query", dev, list(argv if argv is not None else sys.argv[1:]),
                 {"smoke": smoke, "gaussians": n, "width": W, "height": H, "queries": args.queries, "d": D_LD,
                  "n_codes": N_CODES, "d_h": s2.d_h, "stage2": {"iterations_per_level": s2.iterations,
                  "levels": len(LEVELS), "n_pixels": s2.n_pixels, "pool_pixels_per_level": pool_views * per_view,
                  "feature_rows": rows}, "warmup": warm, "iters": iters, "repeats": reps})

    # ---- stage 2
    data = stage2_pool(pool_views * per_view, rows, args.seed)
    with peak_memory(dev) as mem, wall(dev) as w:
        train_stage2(data, s2, dev, seed=args.seed)
    rep.add("stage2_wall_s", f"stage 2 ({len(LEVELS)} levels x {s2.iterations} it)", w["s"], "s", "<= 60 s")
    rep.add("stage2_ms_per_it", "stage 2 per iteration", w["s"] * 1e3 / (len(LEVELS) * s2.iterations), "ms")
    rep.add("stage2_peak_gb", "stage 2 peak GPU memory", mem["gb"], "GB", "<= 8 GB")
    if dev.type == "cuda":  # the same iterations without the CUDA graph (one level, a tenth of the iterations)
        one = Stage2Data(data.levels[:1], data.features, data.codebook)
        eager = replace(s2, iterations=max(100, s2.iterations // 10), cuda_graph=False)
        with wall(dev) as w:
            train_stage2(one, eager, dev, seed=args.seed)
        rep.add("stage2_eager_ms_per_it", "stage 2 per iteration, eager (cuda_graph: false)",
                w["s"] * 1e3 / eager.iterations, "ms")
        prof_cfg = replace(s2, iterations=60, log_every=10, ckpt_every=10)
        for key, graph in (("graph", True), ("eager", False)):  # where an iteration's GPU time goes
            rep.config[f"stage2_profile_{key}"] = profile_fn(
                lambda: train_stage2(one, replace(prof_cfg, cuda_graph=graph), dev, seed=args.seed), dev, steps=1)
            print(profile_table(f"profile, stage 2, 60 iterations of one level ({key})",
                                rep.config[f"stage2_profile_{key}"]), end="\n\n")
    del data

    # ---- a scene to query
    torch.manual_seed(args.seed)
    K, w2c = lerf_cameras_np(8, W, H, args.seed)
    g = random_gaussians(n, K, w2c, W, H, 3, args.seed, dev)
    for t in g.values():
        t.requires_grad_(False)
    field = GaussianFeatureField(n_levels=len(LEVELS), dim=D_LD).to(dev).eval()
    field.set_bounds(g["means"])
    mods = [CodebookAttention(D_LD, D, N_CODES, s2.d_h, seed=args.seed + i).to(dev).eval() for i in range(3)]
    rng = np.random.default_rng(args.seed + 1)
    pos = torch.from_numpy(unit(rng, args.queries, D)).to(dev)  # [Q, 512]
    neg = torch.from_numpy(unit(rng, 4, D)).to(dev)  # [4, 512] stand-ins for object/things/stuff/texture
    Kv, vm = torch.from_numpy(K[:1]).to(dev), torch.from_numpy(w2c[:1]).to(dev)

    def ld() -> torch.Tensor:  # [H, W, d], level 0, the field MLP run for this frame
        return render_ld(g, field, Kv, vm, W, H, 0)[0]

    with torch.no_grad():
        m0 = gaussian_ld_features(g, field)[:, 0].contiguous()  # [N, d] once per scene, as the query stage does

    def ld_cached() -> torch.Tensor:  # [H, W, d]: the query stage's per-frame work
        return render_features(g, m0, Kv, vm, W, H)[0]

    timed = {
        "ld_render": ("LD render (field MLP over N + 16-ch raster)", ld),
        "lang512": ("LD render + attention -> unit 512-D map", lambda: language_features(ld(), mods[0])),
        "relevancy2d": (f"LD render + fast relevancy, Q={args.queries}",
                        lambda: relevancy_maps(ld()[None], mods[:1], pos, neg)),
        "ld_cached": ("LD render of the cached codes m_i (16-ch raster only)", ld_cached),
        "lang512_cached": ("cached codes: LD render + attention -> unit 512-D map",
                           lambda: language_features(ld_cached(), mods[0])),
    }
    with torch.no_grad(), peak_memory(dev) as mem:
        for key, (what, fn) in timed.items():
            t = time_fn(fn, dev, warmup=warm, iters=iters, repeats=reps)
            rep.add(f"{key}_ms", what, t.median, "ms", extra=t.as_dict())
            if key not in ("ld_render", "ld_cached"):
                rep.add(f"{key}_fps", what, 1e3 / t.median, "fps",
                        ">= 200 fps" if key in ("lang512", "lang512_cached") else "")
        out = language_features(ld(), mods[0])  # [H, W, 512]
        norms = out.reshape(-1, D)[:: max(1, H * W // 64)].float().norm(dim=-1)  # a sample of pixels
        assert out.shape == (H, W, D) and torch.allclose(norms, torch.ones_like(norms), atol=1e-2)
        rep.config["lang512_dtype"] = str(out.dtype)
        del out
    rep.add("render_peak_gb", "2D rendering peak GPU memory", mem["gb"], "GB")

    # ---- 3D
    with torch.no_grad(), peak_memory(dev) as mem:
        def codes() -> torch.Tensor:
            return gaussian_ld_features(g, field).permute(1, 0, 2).contiguous()  # [L, N, d]

        t = time_fn(codes, dev, warmup=warm, iters=max(1, iters // 5), repeats=reps)
        rep.add("m_i_ms", "per-Gaussian codes m_i, 3 levels (once per scene)", t.median, "ms", extra=t.as_dict())
        m_levels = codes()
        sel_cfg = Selection3DConfig()
        t = time_fn(lambda: knn_indices(g["means"], sel_cfg.smooth_k), dev, warmup=0, iters=1, repeats=1)
        rep.add("knn_ms", f"{sel_cfg.smooth_k} nearest Gaussians for the relevancy smoothing (once per scene, "
                "scipy cKDTree on the CPU)", t.median, "ms", extra=t.as_dict())
        neighbors = knn_indices(g["means"], sel_cfg.smooth_k)  # [N, k]
        support = torch.ones(n, device=dev)  # every Gaussian a candidate (no stage-1 support in a synthetic bench)

        def query3d():
            return select_gaussians(gaussian_relevancy(m_levels, mods, pos, neg), sel_cfg, support=support,
                                    neighbors=neighbors)

        t = time_fn(query3d, dev, warmup=warm, iters=iters, repeats=reps)
        rep.add("query3d_ms", f"3D query: relevancy over {n:,} Gaussians x 3 levels + selection", t.median, "ms",
                "<= 20 ms", extra=t.as_dict())
        picked = query3d().selected[0]  # [N] bool, query 0
        note = ""
        if int(picked.sum()) == 0:  # random weights may select nothing: render the 1% most relevant instead
            r = gaussian_relevancy(m_levels, mods, pos, neg)[:, :, 0].amax(0)  # [N]
            picked = torch.zeros_like(picked).index_fill_(0, r.topk(max(1, n // 100)).indices, True)
            note = "nothing selected (random weights): the top 1% rendered"
        opa = torch.sigmoid(g["opacities"])
        t = time_fn(lambda: render_selection_mask(g["means"], g["quats"], torch.exp(g["scales"]), opa, picked, vm[0],
                                                  Kv[0], W, H), dev, warmup=warm, iters=iters, repeats=reps)
        rep.add("mask3d_ms", "3D query: render the selection's mask", t.median, "ms", note=note,
                extra={**t.as_dict(), "selected": int(picked.sum())})
    rep.add("query3d_peak_gb", "3D query peak GPU memory", mem["gb"], "GB")
    return rep.finish(args.out)


if __name__ == "__main__":
    main()
