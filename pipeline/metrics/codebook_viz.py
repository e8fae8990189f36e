"""What the codebook captures (paper Fig. "What does the codebook capture?", appendix "Visualization of Codebook
Entries"): per-entry attention heatmaps with the RGB they attend to, and a *purity* number per entry so
"disentangled semantic units" is measured, not only shown.

Attention: a view's rendered LD map M_hat [H, W, d] (stage 1, `render_ld`) through the stage-2 decoder of that
level gives A = softmax(Q(M_hat) K(S)^T / sqrt(d_h)) [H, W, Nc] (`CodebookAttention.attention`).

Purity: with GT object ids per pixel (the oracle masks; 0 = no object, not counted), the attention mass of entry
c on object o, summed over the pixels of the chosen views, is  M[o, c] = sum_{p: obj_p = o} A[p, c]. Then
    purity_c   = max_o M[o, c] / sum_o M[o, c]          (1: all of entry c's mass falls on one object)
    dominant_c = argmax_o M[o, c]
    overall    = sum_c mass_c purity_c / sum_c mass_c   (mass-weighted, mass_c = sum_o M[o, c])
One-hot attention per object gives purity 1 everywhere; uniform attention over objects of equal size gives
1 / n_objects. Entries that receive (almost) no mass carry no evidence: they are reported with their mass so a
reader can ignore them, and the weighted mean ignores them by construction.

Library (tensors / numpy in, numpy out), and `figures()`, the body of `opengaff codebook-viz SCENE [--view NAME]
[--level l] [--k 2] [--views eval|all] [--out DIR]`: a thin driver over a trained scene's stores.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from pipeline.core.errors import ParamError
from pipeline.core.viz import _labelled, heatmap_overlay  # noqa: PLC2701 - the shared tile caption
from pipeline.models.attention import CodebookAttention
from pipeline.render.scene import render_ld


@torch.no_grad()
def view_attention(gaussians: Mapping[str, Tensor], field, decoder: torch.nn.Module, K: Tensor, w2c: Tensor,
                   width: int, height: int, level: int) -> Tensor:
    """A [H, W, Nc] of one view (K [3, 3], w2c [4, 4]) at `level` (index into the trained levels)."""
    if not isinstance(decoder, CodebookAttention):
        raise ParamError(f"codebook_viz: the level-{level} decoder is {type(decoder).__name__}, which has no "
                         "codebook attention (stage2.decoder must be 'attention')")
    ld = render_ld(gaussians, field, K[None], w2c[None], width, height, level)[0]  # [H, W, d]
    return decoder.attention(ld)  # [H, W, Nc]


def object_mass(attn: Tensor, obj: Tensor, n_objects: int) -> Tensor:
    """M [n_objects + 1, Nc]: attention mass per (object id, entry); row 0 (no object) is kept but not used.
    attn [..., Nc] float, obj [...] int in [0, n_objects]."""
    a = attn.reshape(-1, attn.shape[-1]).double()  # [P, Nc]
    ids = obj.reshape(-1).long()  # [P]
    return torch.zeros(n_objects + 1, a.shape[1], dtype=torch.float64, device=a.device).index_add_(0, ids, a)


def object_mass_reference(attn: Tensor, obj: Tensor, n_objects: int) -> Tensor:
    """Loop form of `object_mass` (tests only)."""
    a = attn.reshape(-1, attn.shape[-1]).double()
    ids = obj.reshape(-1).tolist()
    out = torch.zeros(n_objects + 1, a.shape[1], dtype=torch.float64)
    for p, o in enumerate(ids):
        out[o] += a[p]
    return out


@dataclass(frozen=True)
class Purity:
    purity: np.ndarray  # float64 [Nc]; NaN for an entry with no mass on any object
    dominant: np.ndarray  # int64 [Nc] object id (>= 1); 0 where there is no mass
    mass: np.ndarray  # float64 [Nc] attention mass on objects (pixels)
    overall: float  # mass-weighted mean purity


def purity_from_mass(mass: Tensor | np.ndarray) -> Purity:
    """Purity per entry from M [n_objects + 1, Nc] (row 0 = no object, ignored)."""
    m = np.asarray(mass.cpu() if isinstance(mass, Tensor) else mass, np.float64)[1:]  # [O, Nc]
    tot = m.sum(0)  # [Nc]
    with np.errstate(invalid="ignore", divide="ignore"):
        pur = np.where(tot > 0, m.max(0) / tot, np.nan)
    dom = np.where(tot > 0, m.argmax(0) + 1, 0).astype(np.int64)
    overall = float((np.nan_to_num(pur) * tot).sum() / tot.sum()) if tot.sum() > 0 else float("nan")
    return Purity(pur, dom, tot, overall)


def top_entries(mass: Tensor | np.ndarray, obj_id: int, k: int) -> list[int]:
    """The k entries with the most attention mass on object `obj_id` (ties: lower index first)."""
    row = np.asarray(mass.cpu() if isinstance(mass, Tensor) else mass, np.float64)[obj_id]  # [Nc]
    order = np.lexsort((np.arange(len(row)), -row))
    return [int(c) for c in order[:k] if row[c] > 0]


def attended_rgb(rgb: np.ndarray, a: np.ndarray, rel: float = 0.5) -> np.ndarray:
    """The RGB an entry attends to: pixels where its attention is >= rel x its peak in the view; others dimmed."""
    keep = a >= rel * max(float(a.max()), 1e-12)  # [H, W]
    out = (rgb.astype(np.float32) * 0.12).astype(np.uint8)
    out[keep] = rgb[keep]
    return out


def codebook_figure(rgb: np.ndarray, attn: np.ndarray, obj: np.ndarray, names: Mapping[int, str],
                    k: int = 2, title: str = "") -> np.ndarray:
    """One picture: a row per object visible in the view: [object (GT mask) | for each of its top-k entries:
    attention heatmap of the entry, RGB it attends to] -> uint8 [H', W', 3].

    rgb uint8 [H, W, 3]; attn float [H, W, Nc]; obj int [H, W] (0 = none); names {object id: name}."""
    present = [int(o) for o in np.unique(obj) if o > 0]
    if not present:
        raise ParamError("codebook_figure: no GT object is visible in this view")
    mass = object_mass(torch.as_tensor(attn), torch.as_tensor(obj), int(max(present)))
    blank = np.zeros_like(rgb)
    rows = []
    for o in present:
        tiles = [_labelled(np.where((obj == o)[..., None], rgb, blank // 2).astype(np.uint8),
                           names.get(o, f"object {o}"))]
        for c in (top_entries(mass, o, k) + [-1] * k)[:k]:
            if c < 0:
                tiles += [_labelled(blank, "-"), _labelled(blank, "-")]
                continue
            share = float(mass[o, c] / mass[1:, c].sum())
            tiles.append(_labelled(heatmap_overlay(rgb, attn[..., c], vmin=0.0, vmax=1.0),
                                   f"entry {c} ({100 * share:.0f}% here)"))
            tiles.append(_labelled(attended_rgb(rgb, attn[..., c]), f"entry {c} attends"))
        rows.append(np.concatenate(tiles, 1))
    pic = np.concatenate(rows, 0)
    return _labelled(pic, title) if title else pic


def purity_over_views(gaussians, field, decoder: torch.nn.Module, Ks: Tensor, w2cs: Tensor, obj_maps: np.ndarray,
                      level: int, n_objects: int) -> tuple[Purity, np.ndarray]:
    """Purity of every entry of one level's codebook over views (obj_maps int [V, H, W] of the views in Ks /
    w2cs order) -> (Purity, M [n_objects + 1, Nc])."""
    H, W = obj_maps.shape[1:]
    total = None
    for v in range(len(obj_maps)):
        a = view_attention(gaussians, field, decoder, Ks[v], w2cs[v], W, H, level)  # [H, W, Nc]
        m = object_mass(a, torch.as_tensor(obj_maps[v], device=a.device), n_objects).cpu()
        total = m if total is None else total + m
    return purity_from_mass(total), total.numpy()


def purity_table(p: Purity, names: Mapping[int, str], level: str) -> str:
    """Markdown: one line per entry with mass, sorted by mass."""
    lines = [f"## Codebook purity, level `{level}`: mass-weighted mean {p.overall:.3f}", "",
             "| entry | mass (px) | purity | dominant object |", "|---:|---:|---:|---|"]
    for c in np.argsort(-p.mass, kind="stable"):
        if p.mass[c] <= 0:
            continue
        lines.append(f"| {c} | {p.mass[c]:.1f} | {p.purity[c]:.3f} | {names.get(int(p.dominant[c]), '?')} |")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------- `opengaff codebook-viz` (pipeline/cli.py)
def figures(scene: str, view: str | None = None, level: str = "l", k: int = 2, views: Literal["eval", "all"] = "all",
            out: Path | None = None) -> None:
    """The figure of one view and the purity table of a level, from the stores.

    Reads data/artifacts/SCENE/{views,stage1,stage2}.zarr and data/scenes/SCENE/oracle/{masks,objects.json};
    writes OUT (default data/artifacts/SCENE/codebook/) codebook_<view>_<level>.png and purity_<level>.md."""
    from PIL import Image

    from pipeline.core.schemas import VIEWS
    from pipeline.core.store import open_store
    from pipeline.core.viz import save_png
    from pipeline.models.trained import load_decoders, load_stage1
    from pipeline.scene.lerf import read_objects

    if k < 1:
        raise ParamError(f"--k: must be >= 1, got {k}")
    art, scene_dir = Path("data/artifacts") / scene, Path("data/scenes") / scene
    store = open_store(art / "views.zarr", VIEWS)
    model = load_stage1(art / "stage1.zarr", "cpu")
    levels, decoders, _ = load_decoders(art / "stage2.zarr", "cpu")
    if level not in levels:
        raise ParamError(f"--level: {level!r} is not a trained level ({levels})")
    li = levels.index(level)
    names_all = store.names("names")
    stems = [Path(n).stem for n in names_all]
    H, W = store.sizes["H"], store.sizes["W"]

    def oracle(i: int) -> np.ndarray:
        m = Image.open(scene_dir / "oracle" / "masks" / f"{stems[i]}.png")
        if m.size != (W, H):
            m = m.resize((W, H), Image.NEAREST)
        return np.asarray(m).astype(np.int64)

    objects = read_objects(scene_dir)
    n_obj = max(objects) if objects else 0
    Ks, w2cs = torch.as_tensor(store["K"]), torch.as_tensor(store["w2c"])
    pool = np.flatnonzero(store["eval"]) if views == "eval" else np.arange(len(names_all))
    if view is not None and Path(view).stem not in stems:
        raise ParamError(f"--view: {view!r} is not a view of {scene} (e.g. {names_all[0]})")
    vi = stems.index(Path(view).stem) if view else int((np.flatnonzero(store["eval"]).tolist() or [0])[0])
    out = out or art / "codebook"
    attn = view_attention(model.gaussians, model.field, decoders[li], Ks[vi], w2cs[vi], W, H, li)
    rgb = store["images"][vi]  # the captured image: what the entries are read against
    pic = codebook_figure(rgb, attn.numpy(), oracle(vi), objects, k, title=f"{scene} {names_all[vi]} level {level}")
    p1 = save_png(out / f"codebook_{stems[vi]}_{level}.png", pic)
    pur, _ = purity_over_views(model.gaussians, model.field, decoders[li], Ks[pool], w2cs[pool],
                               np.stack([oracle(int(i)) for i in pool]), li, n_obj)
    p2 = out / f"purity_{level}.md"
    p2.write_text(purity_table(pur, objects, level))
    print(f"wrote {p1} and {p2}; mean purity {pur.overall:.3f}")
