"""Rendering a trained scene: RGB, per-Gaussian features, the LD maps of the feature field, and the fused
RGB + LD pass. Training, stage 2, the queries, the viewer and the evaluation all render through here, so none of
them imports the trainer to draw a picture.

`gaussians` is anything mapping the GAUSSIAN_KEYS to raw tensors (the training ParameterDict, or one rebuilt
by `pipeline.models.trained.load_stage1_model` from the stored arrays). `field` is a GaussianFeatureField, or a
PerGaussianFeatures (the "w/o GFF" ablation), in which case the LD features are `gaussians["ld_features"]` [N, L, d].
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Mapping

import torch
from torch import Tensor

from pipeline.models.field import GaussianFeatureField, PerGaussianFeatures
from pipeline.render import footprint_mask, rasterize


def sh_degree_of(gaussians: Mapping[str, Tensor]) -> int:
    """SH degree implied by the coefficient count: K = 1 + shN rows = (degree + 1)^2."""
    return int(round(math.sqrt(1 + gaussians["shN"].shape[1]))) - 1


def render_rgb(gaussians: Mapping[str, Tensor], Ks: Tensor, w2c: Tensor, width: int, height: int,
               sh_degree: int | None = None, *, near_plane: float = 0.01, far_plane: float = 1e10,
               backend: str = "auto", absgrad: bool = False) -> tuple[Tensor, dict]:
    """RGB of C views -> ([C, H, W, 3], rasterizer info). Black background, as in training."""
    g = gaussians
    deg = sh_degree_of(g) if sh_degree is None else sh_degree
    img, _, info = rasterize(
        g["means"], g["quats"], torch.exp(g["scales"]), torch.sigmoid(g["opacities"]),
        torch.cat([g["sh0"], g["shN"]], 1), w2c, Ks, width, height, sh_degree=deg,
        near_plane=near_plane, far_plane=far_plane, backend=backend, absgrad=absgrad,
    )  # fmt: skip
    return img, info


def render_features(gaussians: Mapping[str, Tensor], feats: Tensor, Ks: Tensor, w2c: Tensor, width: int,
                    height: int, *, near_plane: float = 0.01, far_plane: float = 1e10,
                    backend: str = "auto", semantic_opacity: bool = True, with_alpha: bool = False):
    """Rasterize per-Gaussian features [N, D] with the *semantic* opacity (or, semantic_opacity=False: the
    "w/o semantic opacity" ablation, the appearance opacity), black background -> [C, H, W, D]; with_alpha:
    also the accumulated (semantic) alpha [C, H, W, 1]."""
    g = gaussians
    opa = torch.sigmoid(g["sem_opacities"] if semantic_opacity else g["opacities"])  # [N]
    out, alpha, _ = rasterize(
        g["means"], g["quats"], torch.exp(g["scales"]), opa, feats, w2c, Ks,
        width, height, near_plane=near_plane, far_plane=far_plane,
        backgrounds=feats.new_zeros(len(w2c), feats.shape[1]), backend=backend,
    )  # fmt: skip
    return (out, alpha) if with_alpha else out


def field_context(device: torch.device, bf16: bool):
    """bf16 autocast for the field MLP on CUDA (the MLP over all N is a large part of the joint step)."""
    if device.type == "cuda" and bf16:
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def ld_features_of(gaussians: Mapping[str, Tensor], field: GaussianFeatureField | PerGaussianFeatures,
                   level: int | None = None, bf16: bool = False) -> Tensor:
    """m_i of every Gaussian: [N, d] for one level, [N, L, d] for all; from the field F(phi(mu), c), or the
    Gaussians' own `ld_features` when `field` is a PerGaussianFeatures (feature_source = per_gaussian)."""
    if isinstance(field, PerGaussianFeatures):
        return field.features(gaussians["ld_features"], level)
    with field_context(gaussians["means"].device, bf16):
        return field(gaussians["means"], gaussians["sh0"], level).float()


def render_ld(gaussians: Mapping[str, Tensor], field: GaussianFeatureField | PerGaussianFeatures, Ks: Tensor,
              w2c: Tensor, width: int, height: int, level: int, *, near_plane: float = 0.01,
              far_plane: float = 1e10, backend: str = "auto", bf16: bool = False,
              semantic_opacity: bool = True, visible_only: bool | None = None, with_alpha: bool = False):
    """The rendered LD map M_hat of one level (index into the trained levels) for C views -> [C, H, W, d].

    semantic_opacity=False rasterizes with the appearance opacity (only the training of that ablation needs it:
    its stored sem_opacities are a copy of the opacities). Gradients flow if the caller has them enabled (wrap
    in torch.no_grad() for inference); with_alpha: also the accumulated semantic alpha [C, H, W, 1]. visible_only=True evaluates the field on `footprint_mask`'s Gaussians
    only (the same map; visible_only=False is the obvious path the tests compare it with); None = on CPU only,
    where it pays (on CUDA the sync and gathers cost more than the bf16 MLP saves; Stage1Config.field.visible_only).
    """
    if visible_only is None:
        visible_only = gaussians["means"].device.type == "cpu"
    g = gaussians
    if isinstance(field, PerGaussianFeatures) or not visible_only:
        m = ld_features_of(g, field, level, bf16)  # [N, d]
    else:  # the field MLP only where the render can use it (same image: the rest is never drawn)
        n = g["means"].shape[0]
        idx = footprint_mask(g["means"], g["quats"], torch.exp(g["scales"]), w2c, Ks, width, height,
                             near_plane=near_plane, far_plane=far_plane, backend=backend).nonzero()[:, 0]  # [n_vis]
        sub = {"means": g["means"][idx], "sh0": g["sh0"][idx]}  # [n_vis, ...]
        m_vis = ld_features_of(sub, field, level, bf16)  # [n_vis, d]
        m = m_vis.new_zeros(n, m_vis.shape[1]).index_copy(0, idx, m_vis)  # [N, d], zeros never drawn
    return render_features(gaussians, m, Ks, w2c, width, height, near_plane=near_plane, far_plane=far_plane,
                           backend=backend, semantic_opacity=semantic_opacity, with_alpha=with_alpha)


def render_joint(gaussians: Mapping[str, Tensor], field: GaussianFeatureField | PerGaussianFeatures, Ks: Tensor,
                 w2c: Tensor, width: int, height: int, level: int, sh_degree: int, *, near_plane: float = 0.01,
                 far_plane: float = 1e10, bf16: bool = False, semantic_opacity: bool = True):
    """render_rgb and render_ld(with_alpha=True) in ONE fused pass (render/fused.py) -> (rgb [C, H, W, 3], info,
    LD map [C, H, W, d], semantic alpha [C, H, W, 1]); the field runs on every Gaussian (the fused pass needs the
    codes before it knows which Gaussians draw)."""
    g = gaussians
    m = ld_features_of(g, field, level, bf16)  # [N, d]
    opa = torch.sigmoid(g["opacities"])  # [N]
    sem_opa = torch.sigmoid(g["sem_opacities"]) if semantic_opacity else opa  # [N]
    img, _, info = rasterize(
        g["means"], g["quats"], torch.exp(g["scales"]), opa, torch.cat([g["sh0"], g["shN"]], 1), w2c, Ks,
        width, height, sh_degree=sh_degree, near_plane=near_plane, far_plane=far_plane, backend="fused",
        sem_opacities=sem_opa, sem_colors=m,
    )  # fmt: skip
    return img, info, info["sem_render"], info["sem_alphas"]


@torch.no_grad()
def gaussian_ld_features(gaussians: Mapping[str, Tensor], field: GaussianFeatureField | PerGaussianFeatures,
                         chunk: int = 1 << 18, bf16: bool = False) -> Tensor:
    """m_i for every Gaussian and every level -> [N, L, d] float32 (chunked over N to bound memory; bf16 = the
    MLP under `field_context`, as training runs it on CUDA)."""
    if isinstance(field, PerGaussianFeatures):
        return gaussians["ld_features"].detach().float().clone()
    means, sh0 = gaussians["means"], gaussians["sh0"]
    with field_context(means.device, bf16):
        parts = [field(means[i:i + chunk], sh0[i:i + chunk]).float() for i in range(0, len(means), chunk)]
    if not parts:
        return means.new_zeros(0, field.n_levels, field.dim)
    return torch.cat(parts, 0)


def render_ld_levels(gaussians: Mapping[str, Tensor], m: Tensor, Ks: Tensor, w2c: Tensor, width: int, height: int,
                     *, near_plane: float = 0.01, far_plane: float = 1e10, backend: str = "auto",
                     semantic_opacity: bool = True) -> Tensor:
    """Every level's LD map from cached codes m [N, L, d] (`gaussian_ld_features`) -> [C, L, H, W, d].

    Why: m_i does not depend on the view, and the blending weights do not depend on the channel, so one raster
    call of L*d channels gives each level's `render_ld` map (to float rounding) without rerunning the field MLP
    per view and level, and projects and tiles the Gaussians once instead of L times (gsplat still composites
    32 channels at a time)."""
    n, L, d = m.shape
    out = render_features(gaussians, m.reshape(n, L * d), Ks, w2c, width, height, near_plane=near_plane,
                          far_plane=far_plane, backend=backend, semantic_opacity=semantic_opacity)  # [C, H, W, L*d]
    return out.unflatten(-1, (L, d)).permute(0, 3, 1, 2, 4)  # [C, L, H, W, d] (a view)
