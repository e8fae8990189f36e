"""Score a query.zarr: LERF-OVS 2D mIoU / localization, 3D mIoU / Acc@0.25, point mIoU / mAcc, and pictures."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.core.atomic import write_csv
from pipeline.core.errors import ParamError
from pipeline.metrics import lerf2d, lerf3d
from pipeline.metrics.classes import ClassList
from pipeline.metrics.points import point_metrics
from pipeline.scene.labels import CategoryGT, sanitize_category


@dataclass(frozen=True)
class MetricsConfig:
    """`metrics` namespace."""

    protocol: lerf2d.Protocol2DName = "langsplat"  # a name in lerf2d.PROTOCOLS
    mask_thresh: float = lerf2d.MASK_THRESH
    pictures: bool = True

    def validate(self) -> None:
        if not 0.0 <= self.mask_thresh < 1.0:
            raise ParamError("mask_thresh: must be in [0, 1)")


@dataclass
class PairScore:
    frame: str
    category: str
    r2d: lerf2d.Query2DResult
    r3d: lerf3d.Query3DResult
    n_selected: int
    c2d: lerf2d.Query2DResult | None = None  # the same pair on perfect features (pipeline/query/ceiling.py)
    c3d: lerf3d.Query3DResult | None = None


def _clean(x):
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return None if not math.isfinite(float(x)) else round(float(x), 6)
    if isinstance(x, np.integer):
        return int(x)
    return x


def score_pairs(q, cfg: MetricsConfig) -> list[PairScore]:
    frames = q.names("frames")
    cats = q.names("pair_category")
    pf, bp, boxes = q["pair_frame"], q["box_pair"], q["boxes"]
    rel, gt, pred3d, nsel = q.array("relevancy"), q.array("gt"), q.array("pred3d"), q["n_selected"]
    ceiling = "ceiling_relevancy" in q
    c_rel, c_pred = (q.array("ceiling_relevancy"), q.array("ceiling_pred3d")) if ceiling else (None, None)
    out = []

    matched = q["matched"]

    def score(r: np.ndarray, p3: np.ndarray, g: CategoryGT, frame: str, c: str, ok: bool = True):
        r2 = lerf2d.evaluate_query_2d(np.asarray(r, np.float32), g, protocol=cfg.protocol, mask_thresh=cfg.mask_thresh,
                                      matched=ok)
        return r2, lerf3d.evaluate_query_3d(p3 if p3.any() else None, g.mask, frame, c)

    for i, c in enumerate(cats):
        g = CategoryGT(c, np.asarray(gt[i]), boxes[bp == i].astype(np.float64))
        r2, r3 = score(rel[i], np.asarray(pred3d[i]), g, frames[pf[i]], c, bool(matched[i]))
        c2 = c3 = None
        if ceiling:
            c2, c3 = score(c_rel[i], np.asarray(c_pred[i]), g, frames[pf[i]], c)
        out.append(PairScore(frames[pf[i]], c, r2, r3, int(nsel[i]), c2, c3))
    return out


def score_points(q) -> dict:
    out = {}
    if "point_pred" not in q:
        return out
    gt = q["point_gt"]
    for t, cl in enumerate(q.attrs["class_lists"]):
        classes = ClassList(cl["name"], tuple(cl["ids"]), tuple(cl["names"]))
        pm = point_metrics(classes.remap(q["point_pred"][t]), classes.remap(gt), classes.n_classes)
        out[cl["name"]] = pm.as_dict(list(classes.names))
    return out


def score_absent(q) -> dict:
    """The no-match probe: how many phrases naming nothing in the scene got "no match" (0 Gaussians)."""
    n = len(q["absent_selected"])
    if n == 0:
        return {}
    sel, matched, mx = q["absent_selected"], q["absent_matched"], q["absent_max_rel"]
    return {"n_phrases": n, "n_no_match": int((~matched & (sel == 0)).sum()), "gaussians_selected": int(sel.sum()),
            "max_relevancy": float(mx.max())}


def summary(pairs: list[PairScore], points: dict, absent: dict | None = None) -> dict:
    res: dict = {}
    if absent:
        res["no_match"] = absent
    if pairs:
        res["lerf2d"] = lerf2d.summarize([p.r2d for p in pairs]).as_dict()
        res["lerf3d"] = lerf3d.summarize([p.r3d for p in pairs]).as_dict()
        if all(p.c2d is not None for p in pairs):
            c2 = lerf2d.summarize([p.c2d for p in pairs]).as_dict()
            c3 = lerf3d.summarize([p.c3d for p in pairs]).as_dict()
            res["ceiling"] = {"lerf2d": c2, "lerf3d": c3}
            ratio = lambda a, b: a / b if b > 0 else float("nan")  # noqa: E731
            res["of_ceiling"] = {"lerf2d_miou": ratio(res["lerf2d"]["miou"], c2["miou"]),
                                 "lerf2d_loc_acc": ratio(res["lerf2d"]["loc_acc"], c2["loc_acc"]),
                                 "lerf3d_miou": ratio(res["lerf3d"]["miou"], c3["miou"]),
                                 "lerf3d_acc_25": ratio(res["lerf3d"]["acc_25"], c3["acc_25"])}
    if points:
        res["points"] = points
    return _clean(res)


def write_pair_csv(path: Path, pairs: list[PairScore]) -> None:
    write_csv(path, ["pair", "frame", "category", "iou_2d", "loc_hit", "level_2d", "iou_3d", "n_selected"],
              ([i, p.frame, p.category, f"{p.r2d.iou:.6f}", int(p.r2d.hit), p.r2d.level, f"{p.r3d.iou:.6f}",
                p.n_selected] for i, p in enumerate(pairs)))


def write_pictures(folder: Path, q, pairs: list[PairScore]) -> int:
    """One PNG per eval frame: a row per category (RGB | GT | relevancy | 2D prediction | 3D prediction)."""
    from pipeline.core.viz import eval_panel, save_png

    folder.mkdir(parents=True, exist_ok=True)
    frames, rgb, rel = q.names("frames"), q.array("rgb"), q.array("relevancy")
    pf, gt, pred3d = q["pair_frame"], q.array("gt"), q.array("pred3d")
    ceil3d = q.array("ceiling_pred3d") if "ceiling_pred3d" in q else None
    n = 0
    for fi, stem in enumerate(frames):
        rows = []
        for i in np.flatnonzero(pf == fi).tolist():
            p = pairs[i]
            heat = np.asarray(rel[i, p.r2d.level], np.float32)
            ceil = "" if p.c2d is None else f" | ceiling 2D {p.c2d.iou:.2f}, 3D {p.c3d.iou:.2f}"
            rows.append(eval_panel(np.asarray(rgb[fi]), np.asarray(gt[i]), heat, p.r2d.pred_mask,
                                   np.asarray(pred3d[i]),
                                   f"{p.category}: 2D IoU {p.r2d.iou:.2f} {'hit' if p.r2d.hit else 'miss'}, "
                                   f"3D IoU {p.r3d.iou:.2f} ({p.n_selected} Gaussians){ceil}",
                                   ceiling3d=None if ceil3d is None else np.asarray(ceil3d[i])))
        if rows:
            wmax = max(r.shape[1] for r in rows)
            rows = [np.pad(r, ((0, 0), (0, wmax - r.shape[1]), (0, 0))) for r in rows]
            save_png(folder / f"{sanitize_category(stem)}.png", np.concatenate(rows, 0))
            n += 1
    return n


def write_point_plys(folder: Path, q) -> list[Path]:
    """Coloured point clouds of predicted and ground-truth classes per class list (same palette; grey = ignored)."""
    from pipeline.core.viz import label_colors
    from pipeline.scene.ply import write_point_ply

    if "point_pred" not in q:
        return []
    folder.mkdir(parents=True, exist_ok=True)
    xyz, gt, out = q["point_xyz"], q["point_gt"], []
    for t, cl in enumerate(q.attrs["class_lists"]):
        classes = ClassList(cl["name"], tuple(cl["ids"]), tuple(cl["names"]))
        pal = np.concatenate([np.full((1, 3), 128, np.uint8), label_colors(classes.n_classes)], 0)  # 0 = ignored
        for kind, lab in (("pred", classes.remap(q["point_pred"][t])), ("gt", classes.remap(gt))):
            path = folder / f"points_{sanitize_category(cl['name'])}_{kind}.ply"
            write_point_ply(path, xyz, pal[lab], {"label": lab.astype(np.int32)})
            out.append(path)
    return out
