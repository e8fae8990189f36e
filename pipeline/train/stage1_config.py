"""Stage 1 boundary types: the frozen config (every paper / 3DGS setting), the numpy inputs, the result."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from pipeline.core.errors import InputError, ParamError

KNOWN_LEVELS = ("default", "s", "m", "l")
# Settings that change neither the trained arrays nor the trajectory: excluded from the resume key.
_NOT_IN_RUN_KEY = ("log_every", "eval_every", "ckpt_every",
                   "joint_render")  # the same step to float rounding: a checkpoint of either path resumes
CKPT_SCHEMA = 1


@dataclass(frozen=True)
class Stage1Config:
    """Stage 1 settings. Defaults: the paper (30k iterations, appearance-only for the first 15k, lambda_LD 0.01,
    d = 16, 3-layer MLP, width 128) and, for 3DGS itself, gsplat's simple_trainer / DefaultStrategy."""

    iterations: int = 30_000
    feature_start: int = 15_000  # appearance-only phase length; the field trains jointly from here on
    # densification (gsplat DefaultStrategy; refine_stop_iter = densify_until)
    densify_until: int = 15_000
    refine_start: int = 500
    refine_every: int = 100
    reset_every: int = 3000
    pause_refine_after_reset: int = 0
    grow_grad2d: float = 0.0002
    grow_scale3d: float = 0.01
    grow_scale2d: float = 0.05
    prune_opa: float = 0.005
    prune_scale3d: float = 0.1
    prune_scale2d: float = 0.15
    refine_scale2d_stop_iter: int = 0
    absgrad: bool = False
    revised_opacity: bool = False
    fix_opacity_reset: bool = True  # gsplat 1.5.3 never resets opacities (upstream PR #776); True = 3DGS behaviour
    # appearance
    sh_degree: int = 3
    sh_degree_interval: int = 1000
    init_opacity: float = 0.1
    init_sem_opacity: float = 0.1
    # at feature_start: "appearance" copies each Gaussian's opacity into its semantic opacity; "keep" leaves it
    sem_opacity_start: Literal["appearance", "keep"] = "appearance"
    init_scale: float = 1.0
    ssim_lambda: float = 0.2
    near_plane: float = 0.01
    far_plane: float = 1e10
    # learning rates (gsplat simple_trainer); means: x scene_scale, exponential decay to means_lr_final x
    means_lr: float = 1.6e-4
    means_lr_final: float = 0.01
    scales_lr: float = 5e-3
    quats_lr: float = 1e-3
    opacities_lr: float = 5e-2
    sh0_lr: float = 2.5e-3
    shN_lr: float = 2.5e-3 / 20
    sem_opacities_lr: float = 5e-2
    field_lr: float = 1e-3
    field_contract: bool = True  # GaussianFeatureField: contract space outside the middle half (False: clamp to a box)
    # feature field and LD supervision
    lambda_ld: float = 0.01
    lambda_sem_alpha: float = 0.01  # |alpha_s - mask coverage| (pipeline.train.losses.sem_alpha_loss); 0 = off
    pe_freqs: int = 10
    field_width: int = 128
    field_layers: int = 3
    levels: tuple[str, ...] = ("s", "m", "l")
    ld_dim: int = 16
    field_bf16: bool = True  # bf16 autocast for the field MLP on CUDA (ignored on CPU, which stays fp32)
    # the field MLP only on Gaussians the step's views can draw (render.footprint_mask): the same maps, less work,
    # but a host sync and gathers. "auto" = on CPU only: measured with bench/stage1.py it saves ~20% of a joint
    # step on the CPU (smoke sizes: 77 vs 97 ms) and costs 0.9 ms (+4%) on an H100 at 1M Gaussians, 988x731,
    # where the bf16 MLP is cheap
    field_visible_only: Literal["auto", "always", "never"] = "auto"
    # joint steps' rasterization: "two_pass" = RGB and LD in two rasterize() calls (each culled by its own opacity),
    # "fused" = one pass of render/fused.py (one projection with max(o, o_s), one sort; the same images and
    # gradients to float rounding; Triton: on CPU it runs in the interpreter, far too slow for real training).
    # Steps that also densify keep two passes, so the strategy's means2d gradients stay RGB-only.
    joint_render: Literal["two_pass", "fused"] = "two_pass"
    # ablation switches (paper §4); the defaults are the full method
    # "contrastive" (w/o LD supervision): supervised-contrastive loss over SAM mask ids on the rendered LD map
    # instead of L_LD against the PCA codes (pipeline.train.losses.mask_contrastive_loss), weighted by lambda_ld
    ld_supervision: Literal["ld", "contrastive"] = "ld"
    contrastive_temperature: float = 0.1
    contrastive_pixels: int = 4096  # pixels sampled per step (uniformly, with replacement; unmasked ones dropped)
    # "per_gaussian" (w/o Gaussian Feature Field): an independent learnable LD feature per Gaussian
    feature_source: Literal["field", "per_gaussian"] = "field"
    ld_features_lr: float = 2.5e-3  # Adam lr of the per-Gaussian LD features (LangSplat's language-feature lr)
    # False (w/o semantic opacity): LD features rasterized with the appearance opacity; no alpha^s is learned
    semantic_opacity: bool = True
    # batching, init, bookkeeping
    batch_size: int = 1
    frozen_points: bool = False
    random_init_points: int = 0  # > 0: a model without sparse points starts from this many random Gaussians
    # in the frusta (gsplat's random init); 0: such a model is refused (it is almost always a broken import)
    random_init_depth: tuple[float, float] = (0.1, 2.5)  # x scene_scale; only used without sparse points
    seed: int = 0
    log_every: int = 100
    eval_every: int = 0  # 0: evaluate once, at the end
    ckpt_every: int = 2500  # a 1M-Gaussian checkpoint (params + Adam moments) is ~0.7 GB

    def validate(self) -> "Stage1Config":
        """Raise ParamError naming the first bad field (as `stage1.<field>`)."""

        def bad(name: str, why: str) -> None:
            raise ParamError(f"stage1.{name}: {why} (got {getattr(self, name)!r})")

        for name in ("iterations", "refine_every", "reset_every", "sh_degree_interval", "pe_freqs",
                     "field_width", "field_layers", "ld_dim", "batch_size", "log_every",
                     "contrastive_pixels"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                bad(name, "must be a positive integer")
        for name in ("feature_start", "densify_until", "refine_start", "pause_refine_after_reset",
                     "refine_scale2d_stop_iter", "sh_degree", "seed", "eval_every", "ckpt_every", "random_init_points"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                bad(name, "must be a non-negative integer")
        if self.batch_size > 9:  # gsplat's batch scaling of Adam's beta1 = 1 - 0.1 * batch_size must stay > 0
            bad("batch_size", "must be <= 9")
        if self.feature_start > self.iterations:
            bad("feature_start", f"must be <= iterations ({self.iterations})")
        if self.sh_degree > 4:
            bad("sh_degree", "must be <= 4")
        if self.field_layers < 2:
            bad("field_layers", "must be >= 2 (input and output layer)")
        for name in ("means_lr", "scales_lr", "quats_lr", "opacities_lr", "sh0_lr", "shN_lr", "sem_opacities_lr",
                     "field_lr", "init_scale", "near_plane", "contrastive_temperature", "ld_features_lr"):
            v = getattr(self, name)
            if not _finite_number(v) or v <= 0:
                bad(name, "must be a positive number")
        for name in ("lambda_ld", "lambda_sem_alpha", "grow_grad2d", "grow_scale3d", "grow_scale2d", "prune_opa",
                     "prune_scale3d", "prune_scale2d"):
            v = getattr(self, name)
            if not _finite_number(v) or v < 0:
                bad(name, "must be a non-negative number")
        if not _finite_number(self.means_lr_final) or not 0 < self.means_lr_final <= 1:
            bad("means_lr_final", "must be in (0, 1]")
        if not _finite_number(self.ssim_lambda) or not 0 <= self.ssim_lambda <= 1:
            bad("ssim_lambda", "must be in [0, 1]")
        for name in ("init_opacity", "init_sem_opacity"):
            v = getattr(self, name)
            if not _finite_number(v) or not 0 < v < 1:
                bad(name, "must be in (0, 1)")
        if not isinstance(self.far_plane, (int, float)) or self.far_plane <= self.near_plane:
            bad("far_plane", "must be > near_plane")
        lv = self.levels
        if (not isinstance(lv, (tuple, list)) or not lv or len(set(lv)) != len(lv)
                or any(x not in KNOWN_LEVELS for x in lv)):
            bad("levels", f"must be a non-empty tuple of distinct names from {KNOWN_LEVELS}")
        d = self.random_init_depth
        if (not isinstance(d, (tuple, list)) or len(d) != 2 or not all(_finite_number(x) for x in d)
                or not 0 < d[0] < d[1]):
            bad("random_init_depth", "must be (near, far) with 0 < near < far")
        if self.ld_supervision not in ("ld", "contrastive"):
            bad("ld_supervision", "must be 'ld' or 'contrastive'")
        if self.joint_render not in ("two_pass", "fused"):
            bad("joint_render", "must be 'two_pass' or 'fused'")
        if self.field_visible_only not in ("auto", "always", "never"):
            bad("field_visible_only", "must be 'auto', 'always' or 'never'")
        if self.sem_opacity_start not in ("appearance", "keep"):
            bad("sem_opacity_start", "must be 'appearance' or 'keep'")
        if self.feature_source not in ("field", "per_gaussian"):
            bad("feature_source", "must be 'field' or 'per_gaussian'")
        for name in ("absgrad", "revised_opacity", "fix_opacity_reset", "field_bf16", "frozen_points",
                     "field_contract", "semantic_opacity"):
            if not isinstance(getattr(self, name), bool):
                bad(name, "must be a boolean")
        return self

    def run_key(self) -> dict:
        """The settings a checkpoint must share to be resumed (everything but logging cadence)."""
        return {k: v for k, v in dataclasses.asdict(self).items() if k not in _NOT_IN_RUN_KEY}


def _finite_number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass
class Stage1Data:
    """Stage 1 inputs, all numpy (the stage module reads them from the Zarr stores).

    images uint8 [V,H,W,3]; K float [V,3,3]; w2c float [V,4,4] (OpenCV world-to-camera); train_idx / eval_idx
    int [T] / [E] (view indices); points_xyz float [P,3] (P may be 0: random init); points_rgb uint8 [P,3];
    ld_index int32 [V,L,H,W] (row into `codes` per pixel for each configured level, -1 = no mask);
    codes float32 [R,d] (PCA codes of the mask features).
    """

    images: np.ndarray
    K: np.ndarray
    w2c: np.ndarray
    train_idx: np.ndarray
    eval_idx: np.ndarray
    points_xyz: np.ndarray
    points_rgb: np.ndarray
    ld_index: np.ndarray
    codes: np.ndarray

    def validate(self, cfg: Stage1Config, source: str = "stage1 input") -> "Stage1Data":
        """Shapes, dtypes and index ranges; InputError names the field."""

        def bad(name: str, why: str) -> None:
            a = getattr(self, name)
            raise InputError(f"{source} '{name}': {why} (got shape {getattr(a, 'shape', None)}, "
                             f"dtype {getattr(a, 'dtype', None)})")

        im = self.images
        if not isinstance(im, np.ndarray) or im.dtype != np.uint8 or im.ndim != 4 or im.shape[3] != 3 \
                or min(im.shape[:3]) < 1:
            bad("images", "must be uint8 [V,H,W,3] with V, H, W >= 1")
        V, H, W = im.shape[:3]
        for name, shp in (("K", (V, 3, 3)), ("w2c", (V, 4, 4))):
            a = np.asarray(getattr(self, name))
            if a.shape != shp or not np.issubdtype(a.dtype, np.floating) or not np.isfinite(a).all():
                bad(name, f"must be finite float {list(shp)}")
        for name, allow_empty in (("train_idx", False), ("eval_idx", True)):
            a = np.asarray(getattr(self, name))
            if a.ndim != 1 or not (np.issubdtype(a.dtype, np.integer) or a.size == 0) \
                    or (a.size == 0 and not allow_empty):
                bad(name, "must be a 1-D integer array" + ("" if allow_empty else ", non-empty"))
            if a.size and (a.min() < 0 or a.max() >= V):
                bad(name, f"view indices must be in [0, {V})")
        p = np.asarray(self.points_xyz)
        if p.ndim != 2 or p.shape[1] != 3 or not np.isfinite(p).all():
            bad("points_xyz", "must be finite [P,3]")
        c = np.asarray(self.points_rgb)
        if c.shape != p.shape or c.dtype != np.uint8:
            bad("points_rgb", f"must be uint8 [{len(p)},3]")
        L = len(cfg.levels)
        li = self.ld_index
        if not isinstance(li, np.ndarray) or li.dtype != np.int32 or li.shape != (V, L, H, W):
            bad("ld_index", f"must be int32 [{V},{L},{H},{W}] (views, levels {list(cfg.levels)}, H, W)")
        cd = self.codes
        if not isinstance(cd, np.ndarray) or cd.dtype != np.float32 or cd.ndim != 2 or cd.shape[1] != cfg.ld_dim:
            bad("codes", f"must be float32 [R,{cfg.ld_dim}]")
        if li.size and (li.min() < -1 or li.max() >= len(cd)):
            bad("ld_index", f"entries must be -1 or a row of codes in [0, {len(cd)})")
        return self

    def fingerprint(self) -> str:
        """A hash of every array (shape, dtype, bytes): a checkpoint from other data is never resumed."""
        h = hashlib.blake2b(digest_size=16)
        for f in dataclasses.fields(self):
            a = np.ascontiguousarray(getattr(self, f.name))
            h.update(f"{f.name}{a.shape}{a.dtype.str}".encode())
            h.update(memoryview(a.reshape(-1).view(np.uint8)))
        return h.hexdigest()


def run_key_hash(cfg: Stage1Config, data: Stage1Data) -> str:
    """The resume key: schema version + run settings + data fingerprint."""
    blob = json.dumps({"schema": CKPT_SCHEMA, "cfg": cfg.run_key(), "data": data.fingerprint()}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


@dataclass
class Stage1Result:
    """What stage 1 hands back: raw Gaussian arrays (GAUSSIAN_KEYS, plus `ld_features` [N, L, d] when
    feature_source = per_gaussian), the field's state as arrays (empty for per_gaussian; rebuild with
    `load_stage1_model`), curves (one dict per log step: step, loss, l_pho, l_ld, psnr, ld_cos, n_gaussians;
    step = iterations completed; l_ld / ld_cos are NaN before the joint phase), eval_curves (one dict per
    eval_every), final eval metrics, and work_done = iterations run by *this* call (resume-aware)."""

    gaussians: dict[str, np.ndarray]
    field_state: dict[str, np.ndarray]
    curves: list[dict[str, float]]
    eval_curves: list[dict[str, float]]
    metrics: dict[str, float]
    work_done: int
    iterations_done: int
    scene_scale: float
    levels: tuple[str, ...] = field(default_factory=tuple)
    sem_support: np.ndarray | None = None  # float32 [N]: see stage1.semantic_support
