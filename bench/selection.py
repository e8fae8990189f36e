"""Where the 3D selection rule comes from: 3D mIoU of each candidate rule on trained scenes, beside the ceiling.

For every scene given (trained: stage1.zarr, stage2.zarr and the scene's label/ and oracle/ under the repo's data/),
every eval (frame, category) pair is answered by each rule of a small grid -- the "gap" rule (Gaussians within
`gap` of the query's best one) and VALA's min-max rule, each on raw and on kNN-smoothed relevancy -- with the same
candidates, no-match threshold, render and scoring as the query stage (pipeline.query.answer.SceneQuerier), and by
the perfect per-Gaussian oracle labels (the ceiling). Prints one row per (scene, rule): mIoU, share of the ceiling,
Acc@0.25; writes <out>/selection.json. Uses no GPU (CPU renders are fine at demo sizes).

    python -m bench.selection --scenes demo eval_mixed eval_large [--out bench/out]
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import torch

from bench.common import ROOT, Report, parser, setup
from pipeline.core.params import ParamsFile
from pipeline.core.schemas import VIEWS
from pipeline.core.store import open_store
from pipeline.metrics.lerf3d import iou_3d
from pipeline.models.trained import load_decoders, load_stage1
from pipeline.preprocess.embedding import EmbedConfig, make_text_encoder
from pipeline.query.answer import QueryConfig, SceneQuerier, match_frames, oracle_ceiling
from pipeline.query.ceiling import category_ids
from pipeline.query.scores import gaussian_relevancy, select_gaussians
from pipeline.scene.lerf import scale_K

RULES: dict[str, dict] = {
    **{f"gap {g} raw": {"rule": "gap", "gap": g, "smooth_k": 0} for g in (0.1, 0.15, 0.2, 0.25)},
    **{f"gap {g} knn10": {"rule": "gap", "gap": g, "smooth_k": 10} for g in (0.1, 0.15, 0.2, 0.25)},
    **{f"minmax tau {t} raw": {"rule": "minmax", "tau": t, "smooth_k": 0} for t in (0.4, 0.6)},
    **{f"minmax tau {t} knn10": {"rule": "minmax", "tau": t, "smooth_k": 10} for t in (0.4, 0.6)},
}


@torch.no_grad()
def sweep(scene: str, params: Path, device: torch.device) -> dict[str, dict]:
    """{rule name: {"miou", "acc_25", "n_pairs"}} for one trained scene, plus "ceiling"."""
    pf = ParamsFile.load(params)
    prof = pf.profile_of(scene)
    cfg, embed = pf.get("query", prof, QueryConfig), pf.get("embed", prof, EmbedConfig)
    art, sdir = ROOT / "data" / "artifacts" / scene, ROOT / "data" / "scenes" / scene
    views = open_store(art / "views.zarr", VIEWS)
    model = load_stage1(art / "stage1.zarr", device)
    _, decoders, _ = load_decoders(art / "stage2.zarr", device)
    text = make_text_encoder(embed, pf.base(prof).seed, device)
    frames = match_frames(sdir / "label", views.names("names"))
    ceil = oracle_ceiling(model, views, sdir, frames, text, device)
    base = replace(cfg.selection, smooth_k=10)
    sq = SceneQuerier(model, decoders, text, replace(cfg, selection=base), device)  # neighbours for k = 10
    H, W = views.sizes["H"], views.sizes["W"]
    ious: dict[str, list[float]] = {name: [] for name in [*RULES, "ceiling"]}
    for fr in frames:
        h, w = fr.labels.height, fr.labels.width
        Kv = torch.as_tensor(scale_K(views["K"][fr.view], w / W, h / H), device=device)[None]
        vm = torch.as_tensor(views["w2c"][fr.view], device=device)[None]
        cats = [c.category for c in fr.labels.categories]
        rel = gaussian_relevancy(sq.m, decoders, sq.encode(cats), sq.neg, cfg.temperature)  # [L, N, Q]
        for name, over in [*RULES.items(), ("ceiling", None)]:
            if over is None:
                sel = torch.stack([torch.isin(ceil.labels, torch.as_tensor(category_ids(ceil.objects, c),
                                                                           device=ceil.labels.device)) for c in cats])
            else:
                sel = select_gaussians(rel, replace(base, **over), sq.opac, sq.support, sq.neighbors).selected
            for q, c in enumerate(fr.labels.categories):
                pred = sq.mask(sel[q], Kv, vm, w, h).cpu().numpy()
                ious[name].append(iou_3d(pred if pred.any() else None, c.mask))
    return {name: {"miou": float(np.mean(v)), "acc_25": float((np.asarray(v) > 0.25).mean()), "n_pairs": len(v)}
            for name, v in ious.items()}


def main(argv: list[str] | None = None) -> dict:
    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("--scenes", nargs="+", default=["demo"], help="trained scenes under data/ (default demo)")
    p.add_argument("--params", type=Path, default=ROOT / "params.yaml")
    args = p.parse_args(argv)
    device = setup(args)
    rep = Report("selection", device, list(argv if argv is not None else sys.argv[1:]),
                 {"scenes": args.scenes, "rules": RULES})
    for scene in args.scenes:
        res = sweep(scene, args.params, device)
        c = res["ceiling"]["miou"]
        for name, r in res.items():
            share = r["miou"] / c if c > 0 else float("nan")
            rep.add(f"{scene}:{name}", f"{scene}: {name}", r["miou"], "3D mIoU",
                    note=f"{share:.3f} of ceiling, Acc@0.25 {r['acc_25']:.3f}, {r['n_pairs']} pairs",
                    extra={**r, "of_ceiling": share})
    return rep.finish(args.out)


if __name__ == "__main__":
    main()
