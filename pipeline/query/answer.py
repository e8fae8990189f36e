"""Answer the benchmark's text queries on a trained scene: 2D relevancy maps, 3D selections, per-point classes.

The query stage is thin; this is where the eval frames, the label categories and the trained models meet.
Eval frames are rendered at the label's own resolution (intrinsics scaled from the imported view), so GT polygons
are never resampled.

Point benchmark: with frozen points (ScanNet protocol) Gaussian i is point i. Otherwise (a densified LERF-style
scene) each ground-truth point takes the class of its nearest Gaussian among those with opacity >= 0.1
(documented choice; the protocol's opacity filter applied to the candidates instead of the points).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from pipeline.core.errors import InputError, ParamError
from pipeline.core.progress import Progress
from pipeline.metrics.classes import ClassList
from pipeline.query.ceiling import category_ids, oracle_labels, perfect_relevancy
from pipeline.query.relevancy import NEGATIVES
from pipeline.query.scores import (
    Selection3D,
    Selection3DConfig,
    classify_gaussians,
    gaussian_relevancy,
    knn_indices,
    relevancy_maps,
    render_selection_mask,
    select_gaussians,
)
from pipeline.render.scene import gaussian_ld_features, render_ld_levels, render_rgb
from pipeline.scene.labels import FrameLabels, match_label_files
from pipeline.scene.lerf import scale_K


@dataclass(frozen=True)
class QueryConfig:
    """`query` namespace."""

    selection: Selection3DConfig = field(default_factory=Selection3DConfig)
    alpha_thresh: float = 0.7  # OpenGaussian: rendered alpha of the selected Gaussians > 0.7
    temperature: float = 10.0
    negatives: tuple[str, ...] = NEGATIVES
    point_level: str = "l"  # level whose features classify points
    point_min_opacity: float = 0.1
    # phrases asked of every scene to measure the no-match rule: those sharing no word with any object or label
    # category of the scene are scored (each should select 0 Gaussians and give an empty 2D mask)
    absent_phrases: tuple[str, ...] = ()

    def validate(self) -> None:
        if not 0.0 < self.alpha_thresh < 1.0:
            raise ParamError("alpha_thresh: must be in (0, 1)")
        if not self.negatives:
            raise ParamError("negatives: at least one canonical negative is needed")


@dataclass
class EvalFrame:
    labels: FrameLabels
    view: int  # index into views.zarr


def match_frames(label_dir: Path, names: list[str], known: set[str] | None = None,
                 view_hw: tuple[int, int] | None = None) -> list[EvalFrame]:
    """The eval frames: label files matched to views (pipeline.scene.labels.match_label_files)."""
    return [EvalFrame(fr, v) for fr, v in match_label_files(label_dir, names, known, view_hw)]


@dataclass
class FrameAnswer:
    rgb: np.ndarray  # uint8 [H, W, 3] rendered view
    categories: list[str]
    relevancy: np.ndarray  # float32 [Q, L, H, W]
    gt: np.ndarray  # bool [Q, H, W]
    pred3d: np.ndarray  # bool [Q, H, W]
    n_selected: np.ndarray  # int32 [Q]
    level3d: np.ndarray  # int32 [Q]
    max_rel3d: np.ndarray  # float32 [Q]
    matched: np.ndarray  # bool [Q]: the no-match rule did not fire (pipeline.query.scores.Selection3DConfig.no_match)
    ceiling_relevancy: np.ndarray | None = None  # float32 [Q, 1, H, W] of perfect per-pixel features
    ceiling_pred3d: np.ndarray | None = None  # bool [Q, H, W] of the perfect per-Gaussian labels


@dataclass
class Ceiling:
    """What the perfect-feature run needs (pipeline/query/ceiling.py): the scene's oracle objects, each Gaussian's
    oracle label (-1 = none), each eval frame's oracle id map at the label resolution, the oracle text encoder."""

    objects: dict[int, str]
    labels: torch.Tensor  # int64 [N]
    id_maps: list[np.ndarray]  # uint16 [H, W] per eval frame, in `frames` order
    text: object


def absent_in_scene(phrases: tuple[str, ...] | list[str], names: set[str] | list[str]) -> list[str]:
    """The phrases that share no word (lower-cased, stop words aside) with any of the scene's names."""
    from pipeline.preprocess.encoders.oracle import STOP_WORDS, words

    used = {w for n in names for w in words(n)} - STOP_WORDS
    return [p for p in phrases if not (set(words(p)) - STOP_WORDS) & used]


@dataclass
class AbsentAnswers:
    phrases: list[str]
    n_selected: np.ndarray  # int32 [A]
    matched: np.ndarray  # bool [A]
    max_relevancy: np.ndarray  # float32 [A] best candidate Gaussian relevancy


@torch.no_grad()
def ask_absent(sq: "SceneQuerier", phrases: list[str]) -> AbsentAnswers:
    """The no-match probe: every phrase through the same selection as the benchmark queries."""
    if not phrases:
        z = np.zeros(0)
        return AbsentAnswers([], z.astype(np.int32), z.astype(bool), z.astype(np.float32))
    sel = sq.select(sq.encode(list(phrases)))
    return AbsentAnswers(list(phrases), sel.selected.sum(1).cpu().numpy().astype(np.int32),
                         sel.matched.cpu().numpy().astype(bool), sel.max_relevancy.cpu().numpy().astype(np.float32))


class SceneQuerier:
    """Text queries on one trained scene: the one place `query` and `ask` compute relevancy, selections and the
    no-match rule. m_i depends on the (frozen) Gaussians only, so it is computed once; every view rasterizes
    these codes (the same LD maps as render_ld, which would rerun the field MLP per view and level)."""

    @torch.no_grad()
    def __init__(self, model, decoders, text, cfg: QueryConfig, device):
        self.model, self.decoders, self.text, self.cfg, self.device = model, decoders, text, cfg, device
        g = self.g = model.gaussians
        self.neg = torch.as_tensor(text.encode_text(list(cfg.negatives)), device=device)  # [J, D]
        self.m_nld = gaussian_ld_features(g, model.field)  # [N, L, d]
        self.m = self.m_nld.permute(1, 0, 2).contiguous()  # [L, N, d]
        self.scales, self.opac = torch.exp(g["scales"]), torch.sigmoid(g["opacities"])
        sup = model.sem_support
        self.support = sup if sup is not None else torch.full_like(self.opac, float("inf"))  # old store: all
        k = cfg.selection.smooth_k
        self.neighbors = knn_indices(g["means"], k) if k > 0 else None  # [N, k], once per scene

    def encode(self, texts: list[str]) -> torch.Tensor:
        return torch.as_tensor(self.text.encode_text(texts), device=self.device)  # [Q, D]

    @torch.no_grad()
    def select(self, pos: torch.Tensor, selection: Selection3DConfig | None = None):
        """3D: Selection3D of unit texts pos [Q, D] (pipeline.query.scores.select_gaussians: candidates, no match).
        selection: another threshold/level than the configured one (the viewer's controls); same rule."""
        rel3d = gaussian_relevancy(self.m, self.decoders, pos, self.neg, self.cfg.temperature)  # [L, N, Q]
        sel_cfg = selection or self.cfg.selection
        if sel_cfg.smooth_k > self.cfg.selection.smooth_k:
            raise ValueError("selection.smooth_k beyond the neighbours computed for the configured one")
        return select_gaussians(rel3d, sel_cfg, self.opac, self.support, self.neighbors)

    @torch.no_grad()
    def maps(self, pos: torch.Tensor, Kv: torch.Tensor, vm: torch.Tensor, W: int, H: int) -> torch.Tensor:
        """2D: relevancy [L, Q, H, W] float32 of one view (Kv [1, 3, 3], vm [1, 4, 4])."""
        return self.relevancy(self.ld_maps(Kv, vm, W, H), pos)

    @torch.no_grad()
    def ld_maps(self, Kv: torch.Tensor, vm: torch.Tensor, W: int, H: int) -> torch.Tensor:
        """Every level's LD map of one view -> [L, H, W, d] (one raster call; text-independent, so a viewer
        keeps it while only the text changes)."""
        return render_ld_levels(self.g, self.m_nld, Kv, vm, W, H)[0]

    @torch.no_grad()
    def relevancy(self, ld: torch.Tensor, pos: torch.Tensor, level: int | None = None) -> torch.Tensor:
        """LD maps [L, H, W, d] -> relevancy [L, Q, H, W] float32, or [1, Q, H, W] of one `level`."""
        if level is None:
            return relevancy_maps(ld, self.decoders, pos, self.neg, self.cfg.temperature)
        return relevancy_maps(ld[level:level + 1], self.decoders[level:level + 1], pos, self.neg,
                              self.cfg.temperature)

    @torch.no_grad()
    def mask(self, selected: torch.Tensor, Kv: torch.Tensor, vm: torch.Tensor, W: int, H: int) -> torch.Tensor:
        """The selected Gaussians alone, rendered with their own opacity: alpha > alpha_thresh -> bool [H, W]."""
        g = self.g
        return render_selection_mask(g["means"], g["quats"], self.scales, self.opac, selected, vm[0], Kv[0], W, H,
                                     self.cfg.alpha_thresh)

    @torch.no_grad()
    def rgb(self, Kv: torch.Tensor, vm: torch.Tensor, W: int, H: int) -> np.ndarray:
        img, _ = render_rgb(self.g, Kv, vm, W, H)
        return (img[0].clamp(0, 1) * 255).round().to(torch.uint8).cpu().numpy()


@dataclass
class ViewAnswer:
    """Texts asked at one view: what `query` (every eval frame) and `ask` (one text) both compute."""

    pos: torch.Tensor        # [Q, D] unit text embeddings
    relevancy: torch.Tensor  # float32 [L, Q, H, W] 2D relevancy per level
    selection: Selection3D   # the 3D answer (selected Gaussians, level, no-match rule)
    pred3d: torch.Tensor     # bool [Q, H, W] the selection rendered: alpha > alpha_thresh


@torch.no_grad()
def answer_view(sq: SceneQuerier, texts: list[str], Kv: torch.Tensor, vm: torch.Tensor, W: int, H: int
                ) -> ViewAnswer:
    """2D relevancy per level and the 3D selection rendered to a mask, of `texts` at one view (Kv [1, 3, 3],
    vm [1, 4, 4])."""
    pos = sq.encode(texts)  # [Q, D]
    rel2d = sq.maps(pos, Kv, vm, W, H)  # [L, Q, H, W]
    sel = sq.select(pos)
    pred = torch.stack([sq.mask(sel.selected[q], Kv, vm, W, H) for q in range(len(texts))])  # [Q, H, W]
    return ViewAnswer(pos, rel2d, sel, pred)


@torch.no_grad()
def answer_frames(sq: SceneQuerier, frames: list[EvalFrame], K: np.ndarray, w2c: np.ndarray,
                  view_hw: tuple[int, int], ceiling: Ceiling | None = None) -> list[FrameAnswer]:
    """`answer_view` of every eval frame's categories, at the label's resolution; with `ceiling`, the same
    protocol on perfect features beside them."""
    cfg, device = sq.cfg, sq.device
    out = []
    with Progress(len(frames), "query frames", unit="frames") as prog:
        for fr in frames:
            H, W = fr.labels.height, fr.labels.width
            Kv = torch.as_tensor(scale_K(K[fr.view], W / view_hw[1], H / view_hw[0]), device=device)[None]
            vm = torch.as_tensor(w2c[fr.view], device=device)[None]
            cats = [c.category for c in fr.labels.categories]
            a = answer_view(sq, cats, Kv, vm, W, H)
            sel = a.selection
            ceil_rel = ceil_pred = None
            if ceiling is not None:
                fi = len(out)
                ceil_rel = perfect_relevancy(ceiling.id_maps[fi], ceiling.objects, ceiling.text, a.pos, sq.neg,
                                             cfg.temperature)[:, None].cpu().numpy()  # [Q, 1, H, W]
                lab = ceiling.labels.to(device)
                ceil_pred = np.stack([sq.mask(torch.isin(lab, torch.as_tensor(
                    category_ids(ceiling.objects, c), dtype=lab.dtype, device=lab.device)), Kv, vm, W, H).cpu().numpy()
                    for c in cats])  # [Q, H, W]
            out.append(FrameAnswer(
                rgb=sq.rgb(Kv, vm, W, H), categories=cats,
                relevancy=a.relevancy.permute(1, 0, 2, 3).cpu().numpy().astype(np.float32),
                gt=np.stack([c.mask for c in fr.labels.categories]).astype(bool), pred3d=a.pred3d.cpu().numpy(),
                n_selected=sel.selected.sum(1).cpu().numpy().astype(np.int32),
                level3d=sel.level.cpu().numpy().astype(np.int32),
                max_rel3d=sel.max_relevancy.cpu().numpy().astype(np.float32),
                matched=sel.matched.cpu().numpy().astype(bool),
                ceiling_relevancy=ceil_rel, ceiling_pred3d=ceil_pred))
            prog.update(1)
    return out


def oracle_ceiling(model, views, scene_dir: Path, frames: list[EvalFrame], text, device) -> Ceiling:
    """The perfect-feature inputs of a scene with oracle/ ground truth: Gaussian labels voted over the training
    views' id maps, and each eval frame's id map at its label resolution."""
    import cv2

    from pipeline.preprocess.encoders.oracle import read_id_map
    from pipeline.scene.lerf import read_objects

    H, W = views.sizes["H"], views.sizes["W"]
    names = views.names("names")
    masks = Path(scene_dir) / "oracle" / "masks"

    def id_map(name: str, h: int, w: int) -> np.ndarray:
        ids = read_id_map(masks / f"{Path(name).stem}.png")
        return ids if ids.shape == (h, w) else cv2.resize(ids, (w, h), interpolation=cv2.INTER_NEAREST)

    train = np.flatnonzero(views["train"])
    g = model.gaussians
    Ks = torch.as_tensor(views["K"][train], device=device)
    w2c = torch.as_tensor(views["w2c"][train], device=device)
    labels = oracle_labels(g, Ks, w2c, [id_map(names[v], H, W) for v in train.tolist()], W, H)
    label_masks = Path(scene_dir) / "oracle" / "label_masks"  # id maps at the label resolution, where written

    def label_map(f: EvalFrame) -> np.ndarray:
        p = label_masks / f"{f.labels.stem}.png"
        if p.is_file():
            ids = read_id_map(p)
            if ids.shape == (f.labels.height, f.labels.width):
                return ids
        return id_map(names[f.view], f.labels.height, f.labels.width)

    eval_maps = [label_map(f) for f in frames]
    return Ceiling(read_objects(Path(scene_dir)), labels, eval_maps, text)


@torch.no_grad()
def classify_points(model, decoders, levels: list[str], text, classes: ClassList, points_xyz: np.ndarray,
                    cfg: QueryConfig, frozen: bool, device) -> tuple[np.ndarray, np.ndarray]:
    """-> (predicted raw class id from `classes.ids` per ground-truth point, ignore bool [P]).

    With frozen points the protocol excludes points whose Gaussian has sigmoid(opacity) < 0.1 (ignore = True);
    otherwise no point is ignored and only Gaussians above that opacity are candidates for the nearest one."""
    if cfg.point_level not in levels:
        raise ParamError(f"point_level: {cfg.point_level!r} is not a trained level ({levels})")
    li = levels.index(cfg.point_level)
    g = model.gaussians
    m = gaussian_ld_features(g, model.field)[:, li]  # [N, d]
    cls_text = torch.as_tensor(text.encode_text(list(classes.names)), device=device)  # [K, D]
    k = classify_gaussians(m, decoders[li], cls_text).cpu().numpy()  # [N] in [0, K)
    ids = np.asarray(classes.ids, np.int32)[k]  # [N]
    keep = torch.sigmoid(g["opacities"]).cpu().numpy() >= cfg.point_min_opacity  # [N]
    if frozen:
        if len(ids) != len(points_xyz):
            raise InputError(f"frozen points: {len(ids)} Gaussians but {len(points_xyz)} ground-truth points")
        return ids.astype(np.int32), ~keep
    none = np.zeros(len(points_xyz), bool)
    if not keep.any():
        return np.zeros(len(points_xyz), np.int32), none
    from scipy.spatial import cKDTree

    tree = cKDTree(g["means"].detach().cpu().numpy()[keep])
    _, nn = tree.query(points_xyz, k=1)
    return ids[keep][nn].astype(np.int32), none
