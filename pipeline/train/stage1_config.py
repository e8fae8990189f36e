"""Stage 1 boundary types: the frozen config (every paper / 3DGS setting), the numpy inputs, the result."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from typing import Literal, get_args

import numpy as np

from pipeline.core.errors import InputError, ParamError
from pipeline.core.params import check, study

Level = Literal["default", "s", "m", "l"]
KNOWN_LEVELS: tuple[str, ...] = get_args(Level)
# Settings that change neither the trained arrays nor the trajectory: excluded from the resume key.
_NOT_IN_RUN_KEY = ("schedule.log_every", "schedule.eval_every", "schedule.ckpt_every",
                   "field.joint_render")  # the same step to float rounding: a checkpoint of either path resumes
CKPT_SCHEMA = 2  # 2: the nested config (1: flat, with the seed inside)

# The loader (pipeline.core.params.from_dict) has checked every type, Literal choice and tuple length before
# `validate` runs; what is left are the ranges and rules between fields. A ParamError names the field relative to
# its group; the loader prefixes the path (`params.yaml: stage1.schedule.feature_start: ...`).


def _require(cfg: object, name: str, ok: bool, why: str) -> None:
    if not ok:
        raise ParamError(f"{name}: {why} (got {getattr(cfg, name)!r})")


def _at_least(cfg: object, low: float, *names: str) -> None:
    for name in names:
        _require(cfg, name, getattr(cfg, name) >= low, f"must be >= {low}")


def _positive(cfg: object, *names: str) -> None:
    for name in names:
        _require(cfg, name, getattr(cfg, name) > 0, "must be > 0")


@dataclass(frozen=True)
class ScheduleConfig:
    """How long, in which phases, how many views a step; and the bookkeeping cadence (not in the resume key)."""

    iterations: int = 30_000
    feature_start: int = 15_000  # appearance-only phase length; the field trains jointly from here on
    batch_size: int = 1
    log_every: int = 100
    eval_every: int = 0  # 0: evaluate once, at the end
    ckpt_every: int = 2500  # a 1M-Gaussian checkpoint (params + Adam moments) is ~0.7 GB

    def validate(self) -> None:
        _at_least(self, 1, "iterations", "batch_size", "log_every")
        _at_least(self, 0, "feature_start", "eval_every", "ckpt_every")
        # gsplat's batch scaling of Adam's beta1 = 1 - 0.1 * batch_size must stay > 0
        _require(self, "batch_size", self.batch_size <= 9, "must be <= 9")
        _require(self, "feature_start", self.feature_start <= self.iterations,
                 f"must be <= iterations ({self.iterations})")


@dataclass(frozen=True)
class AppearanceConfig:
    """3DGS itself (gsplat's simple_trainer): SH, the photometric loss, the init, the learning rates."""

    sh_degree: int = 3
    sh_degree_interval: int = 1000
    ssim_lambda: float = 0.2
    init_opacity: float = 0.1
    init_scale: float = 1.0
    near_plane: float = 0.01
    far_plane: float = 1e10
    # learning rates; means: x scene_scale, exponential decay to means_lr_final x
    means_lr: float = 1.6e-4
    means_lr_final: float = 0.01
    scales_lr: float = 5e-3
    quats_lr: float = 1e-3
    opacities_lr: float = 5e-2
    sh0_lr: float = 2.5e-3
    shN_lr: float = 2.5e-3 / 20
    frozen_points: bool = False  # every sparse point is a Gaussian whose mean never moves (no densification)
    random_init_points: int = 0  # > 0: a model without sparse points starts from this many random Gaussians
    # in the frusta (gsplat's random init); 0: such a model is refused (it is almost always a broken import)
    random_init_depth: tuple[float, float] = (0.1, 2.5)  # x scene_scale; only used without sparse points

    def validate(self) -> None:
        _at_least(self, 0, "sh_degree", "random_init_points")
        _require(self, "sh_degree", self.sh_degree <= 4, "must be <= 4")
        _at_least(self, 1, "sh_degree_interval")
        _positive(self, "means_lr", "scales_lr", "quats_lr", "opacities_lr", "sh0_lr", "shN_lr", "init_scale",
                  "near_plane")
        _require(self, "means_lr_final", 0 < self.means_lr_final <= 1, "must be in (0, 1]")
        _require(self, "ssim_lambda", 0 <= self.ssim_lambda <= 1, "must be in [0, 1]")
        _require(self, "init_opacity", 0 < self.init_opacity < 1, "must be in (0, 1)")
        _require(self, "far_plane", self.far_plane > self.near_plane, "must be > near_plane")
        near, far = self.random_init_depth
        _require(self, "random_init_depth", 0 < near < far, "must be (near, far) with 0 < near < far")


@dataclass(frozen=True)
class DensifyConfig:
    """Densification: gsplat's DefaultStrategy, under its own field names (Stage1Strategy is built from this
    group as it is; see stage1_strategy.py), plus our fix of its opacity reset."""

    refine_start_iter: int = 500
    refine_stop_iter: int = 15_000  # densification and the opacity reset stop here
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

    def validate(self) -> None:
        _at_least(self, 1, "refine_every", "reset_every")
        _at_least(self, 0, "refine_start_iter", "refine_stop_iter", "pause_refine_after_reset",
                  "refine_scale2d_stop_iter", "grow_grad2d", "grow_scale3d", "grow_scale2d", "prune_opa",
                  "prune_scale3d", "prune_scale2d")


@dataclass(frozen=True)
class FieldConfig:
    """The Gaussian Feature Field, its semantic opacity and the LD supervision (paper: d = 16, 3-layer MLP,
    width 128, lambda_LD 0.01)."""

    levels: tuple[Level, ...] = ("s", "m", "l")
    ld_dim: int = 16
    pe_freqs: int = 10
    width: int = 128
    layers: int = 3
    contract: bool = True  # GaussianFeatureField: contract space outside the middle half (False: clamp to a box)
    lr: float = 1e-3
    bf16: bool = True  # bf16 autocast for the field MLP on CUDA (ignored on CPU, which stays fp32)
    # the field MLP only on Gaussians the step's views can draw (render.footprint_mask): the same maps, less work,
    # but a host sync and gathers. "auto" = on CPU only: measured with bench/stage1.py it saves ~20% of a joint
    # step on the CPU (smoke sizes: 77 vs 97 ms) and costs 0.9 ms (+4%) on an H100 at 1M Gaussians, 988x731,
    # where the bf16 MLP is cheap
    visible_only: Literal["auto", "always", "never"] = "auto"
    lambda_ld: float = 0.01
    lambda_sem_alpha: float = 0.01  # |alpha_s - mask coverage| (pipeline.train.losses.sem_alpha_loss); 0 = off
    init_sem_opacity: float = 0.1
    sem_opacities_lr: float = 5e-2
    # at feature_start: "appearance" copies each Gaussian's opacity into its semantic opacity; "keep" leaves it
    sem_opacity_start: Literal["appearance", "keep"] = "appearance"
    # joint steps' rasterization: "two_pass" = RGB and LD in two rasterize() calls (each culled by its own opacity),
    # "fused" = one pass of render/fused.py (one projection with max(o, o_s), one sort; the same images and
    # gradients to float rounding; Triton: on CPU it runs in the interpreter, far too slow for real training).
    # Steps that also densify keep two passes, so the strategy's means2d gradients stay RGB-only.
    joint_render: Literal["two_pass", "fused"] = "two_pass"

    def validate(self) -> None:
        _require(self, "levels", len(self.levels) > 0 and len(set(self.levels)) == len(self.levels),
                 f"must be a non-empty list of distinct names from {list(KNOWN_LEVELS)}")
        _at_least(self, 1, "ld_dim", "pe_freqs", "width")
        _require(self, "layers", self.layers >= 2, "must be >= 2 (input and output layer)")
        _positive(self, "lr", "sem_opacities_lr")
        _at_least(self, 0, "lambda_ld", "lambda_sem_alpha")
        _require(self, "init_sem_opacity", 0 < self.init_sem_opacity < 1, "must be in (0, 1)")


@dataclass(frozen=True)
class AblationConfig:
    """The paper's ablation switches (§4); the defaults are the full method."""

    # "contrastive" (w/o LD supervision): supervised-contrastive loss over SAM mask ids on the rendered LD map
    # instead of L_LD against the PCA codes (pipeline.train.losses.mask_contrastive_loss), weighted by lambda_ld
    ld_supervision: Literal["ld", "contrastive"] = field(
        default="ld", metadata=study(("wo-ld", "w/o LD supervision (contrastive)", "contrastive")))
    contrastive_temperature: float = 0.1
    contrastive_pixels: int = 4096  # pixels sampled per step (uniformly, with replacement; unmasked ones dropped)
    # "per_gaussian" (w/o Gaussian Feature Field): an independent learnable LD feature per Gaussian
    feature_source: Literal["field", "per_gaussian"] = field(
        default="field", metadata=study(("wo-gff", "w/o Gaussian Feature Field", "per_gaussian")))
    ld_features_lr: float = 2.5e-3  # Adam lr of the per-Gaussian LD features (LangSplat's language-feature lr)
    # False (w/o semantic opacity): LD features rasterized with the appearance opacity; no alpha^s is learned
    semantic_opacity: bool = field(default=True, metadata=study(("wo-sem-opacity", "w/o semantic opacity", False)))

    def validate(self) -> None:
        _positive(self, "contrastive_temperature", "ld_features_lr")
        _at_least(self, 1, "contrastive_pixels")


@dataclass(frozen=True)
class Stage1Config:
    """The `stage1` namespace. Defaults: the paper (30k iterations, appearance-only for the first 15k,
    lambda_LD 0.01, d = 16, 3-layer MLP, width 128) and, for 3DGS itself, gsplat's simple_trainer /
    DefaultStrategy. The seed is base.seed, given to train_stage1 (one seed for every stage)."""

    schedule: ScheduleConfig = dataclasses.field(default_factory=ScheduleConfig)
    appearance: AppearanceConfig = dataclasses.field(default_factory=AppearanceConfig)
    densify: DensifyConfig = dataclasses.field(default_factory=DensifyConfig)
    field: FieldConfig = dataclasses.field(default_factory=FieldConfig)
    ablation: AblationConfig = dataclasses.field(default_factory=AblationConfig)

    def checked(self) -> "Stage1Config":
        """This config through the params loader's checks (types, then every group's rules): a config built in
        Python (tests, benchmarks) fails as params.yaml would, naming `stage1.<group>.<field>`."""
        return check(self, "stage1")

    def run_key(self) -> dict:
        """The settings a checkpoint must share to be resumed (everything but the logging cadence)."""
        key = dataclasses.asdict(self)
        for path in _NOT_IN_RUN_KEY:
            group, name = path.split(".")
            del key[group][name]
        return key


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
        levels, ld_dim = cfg.field.levels, cfg.field.ld_dim
        L = len(levels)
        li = self.ld_index
        if not isinstance(li, np.ndarray) or li.dtype != np.int32 or li.shape != (V, L, H, W):
            bad("ld_index", f"must be int32 [{V},{L},{H},{W}] (views, levels {list(levels)}, H, W)")
        cd = self.codes
        if not isinstance(cd, np.ndarray) or cd.dtype != np.float32 or cd.ndim != 2 or cd.shape[1] != ld_dim:
            bad("codes", f"must be float32 [R,{ld_dim}]")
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


def run_key_hash(cfg: Stage1Config, data: Stage1Data, seed: int) -> str:
    """The resume key: schema version + run settings + seed + data fingerprint."""
    blob = json.dumps({"schema": CKPT_SCHEMA, "cfg": cfg.run_key(), "seed": seed, "data": data.fingerprint()},
                      sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


@dataclass
class Stage1Result:
    """What stage 1 hands back: raw Gaussian arrays (GAUSSIAN_KEYS, plus `ld_features` [N, L, d] when
    feature_source = per_gaussian), the field's state as arrays (empty for per_gaussian; rebuild with
    `load_stage1_model`), curves (one dict per log step: step, loss, l_pho, l_ld, psnr, ld_cos, n_gaussians;
    step = iterations completed; l_ld / ld_cos are NaN before the joint phase), eval_curves (one dict per
    schedule.eval_every), final eval metrics, and work_done = iterations run by *this* call (resume-aware)."""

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
