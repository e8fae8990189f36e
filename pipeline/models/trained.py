"""Load trained artifacts back into modules: the one place stage1.zarr / stage2.zarr become torch objects."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch

from pipeline.core.errors import InputError
from pipeline.core.schemas import STAGE1, STAGE2
from pipeline.core.store import open_store
from pipeline.models.attention import DecoderState
from pipeline.models.field import GaussianFeatureField, PerGaussianFeatures
from pipeline.models.gaussians import gaussians_from_numpy


def load_stage1_model(gaussians: Mapping[str, np.ndarray], field_state: Mapping[str, np.ndarray],
                      device: torch.device | str = "cpu", source: str = "stage1",
                      ) -> tuple[torch.nn.ParameterDict, GaussianFeatureField | PerGaussianFeatures]:
    """Rebuild (Gaussians, field) from a Stage1Result's arrays (or the stored copies), in eval mode.

    With an `ld_features` array [N, L, d] among the Gaussians (feature_source = per_gaussian) the "field" is a
    PerGaussianFeatures and `field_state` must be empty (one source of LD features, never two)."""
    g = gaussians_from_numpy(dict(gaussians), device=device, source=source)
    for p in g.values():
        p.requires_grad_(False)
    if "ld_features" in g:
        if len(field_state):
            raise InputError(f"{source}: has both per-Gaussian 'ld_features' and field weights "
                             f"('{sorted(field_state)[0]}'); expected one of them")
        _, n_levels, dim = g["ld_features"].shape
        return g, PerGaussianFeatures(n_levels, dim).to(device).eval()
    f = GaussianFeatureField.from_arrays(field_state, device=device, source=source).eval()
    return g, f



@dataclass
class Stage1Model:
    gaussians: torch.nn.ParameterDict
    field: torch.nn.Module
    levels: tuple[str, ...]
    scene_scale: float
    sem_support: torch.Tensor | None = None  # float32 [N] (stage1.semantic_support); None in older stores


def load_stage1(path, device) -> Stage1Model:
    s = open_store(path, STAGE1)
    arrays = {f.name: s[f.name] for f in STAGE1.fields if (not f.optional or f.name in s) and f.name != "sem_support"}
    g, f = load_stage1_model(arrays, s.prefixed("field."), device=device, source=str(path))
    sup = torch.as_tensor(s["sem_support"], device=device) if "sem_support" in s else None
    return Stage1Model(g, f, tuple(s.attrs["levels"]), float(s.attrs["scene_scale"]), sup)


def decoder_states_to_arrays(states: dict[str, DecoderState]) -> tuple[dict[str, np.ndarray], dict]:
    """-> (stage2.zarr's decoder.<level>.<name> arrays, its attrs["decoders"]); `load_decoders` reads them back."""
    arrays, meta = {}, {}
    for lv, st in states.items():
        for k, a in st.arrays.items():
            arrays[f"decoder.{lv}.{k}"] = np.asarray(a, np.float32)
        meta[lv] = st.meta()
    return arrays, meta


def load_decoders(path, device) -> tuple[list[str], list[torch.nn.Module], object]:
    """-> (levels, one eval-mode decoder per level, the store)."""
    s = open_store(path, STAGE2)
    levels = list(s.attrs["levels"])
    mods = []
    for lv in levels:
        st = DecoderState.from_meta(s.attrs["decoders"][lv], s.prefixed(f"decoder.{lv}."))
        mods.append(st.to_module(device))
    return levels, mods, s
