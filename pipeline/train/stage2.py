"""Stage 2 (paper §3.3): train the codebook attention per level, stage 1 frozen.

Loss per sampled masked pixel, averaged over the batch:
    L = (1 - cos(L, L_hat)) + L1(L, L_hat) + lambda_entropy * entropy(A)
L1 is the mean absolute difference over the D channels (torch's l1_loss), not the sum: with D = 512 a summed L1
would outweigh the cosine term ~500x and the paper gives the two terms equal weight.

Memory (why a pixel pool): 200 views of 988x731 at d = 16 are 4.6 GB of fp16 LD maps per level, and dense 512-D
targets would be 150x that. Instead `build_pools` streams views through `PixelPoolBuilder`, which keeps up to
`pool_per_view` uniformly sampled *masked* pixels per view: their rendered LD value (fp16 [P, d]) and the int32 row
of their mask's CLIP feature in the shared table `features` [R, D]. 200 views x 65,536 = 13 M pixels = 0.5 GB per
level on the GPU; each iteration draws `n_pixels` of them with replacement from a seeded torch.Generator on the
device and gathers the targets through the row index. Neighbouring pixels of one mask share the target and have
nearly equal LD values, so the pool loses little against sampling all ~100 M masked pixels.

Optimiser: Adam, constant learning rates (lr for Q/K or the MLP, lr_codebook for S). Constant rates make an
extended run (more iterations, same settings) exactly a resume, so `iterations` is left out of the config hash.
"""

from __future__ import annotations

import hashlib
import json
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from pipeline.core.errors import InputError, ParamError, TrainingError
from pipeline.core.params import check, study
from pipeline.core.progress import Progress, log
from pipeline.models.attention import (
    DECODERS,
    CodebookAttention,
    Decoder,
    DecoderName,
    DecoderState,
    attention_entropy,
)
from pipeline.models.field import GaussianFeatureField, PerGaussianFeatures
from pipeline.render.scene import gaussian_ld_features, render_ld, render_ld_levels
from pipeline.train.checkpoint import load_checkpoint, save_checkpoint

CKPT_VERSION = 1


@dataclass(frozen=True)
class Stage2Config:
    """The `stage2` namespace. The seed is base.seed, given to train_stage2 (one seed for every stage)."""

    iterations: int = 10000
    n_pixels: int = 32768             # sampled masked pixels per iteration (paper: ~32k)
    d_h: int = 128
    lr: float = 1.0e-3                # Adam lr of Q/K (or of the MLP decoder)
    lr_codebook: float = 1.0e-3       # Adam lr of the codebook S
    lambda_entropy: float = field(default=0.001, metadata=study(("entropy-0", "λ_entropy = 0", 0.0),
                                                                 ("entropy-0p01", "λ_entropy = 0.01", 0.01)))
    # random: seeded unit-Gaussian rows, same size
    codebook_init: Literal["kmeans", "random"] = field(
        default="kmeans", metadata=study(("wo-codebook", "w/o structured codebook (random init)", "random")))
    attention_init: Literal["centroids", "random"] = "centroids"  # Q/K start as nearest-centroid (see _centers)
    # mlp: the "w/o attention" ablation (DECODERS)
    decoder: DecoderName = field(default="attention", metadata=study(("wo-attention", "w/o attention (3-layer MLP)",
                                                                       "mlp")))
    mlp_hidden: int = 256
    pool_per_view: int = 65536        # masked pixels kept per view in the training pool (PixelPoolBuilder)
    usage_pixels: int = 262144        # pool pixels scored at the end for the usage histogram / final cos
    log_every: int = 100
    ckpt_every: int = 1000            # must be a multiple of log_every
    cuda_graph: bool = True           # on CUDA, replay each iteration from a captured CUDA graph (see _Iteration)

    def validate(self) -> None:
        """Ranges and rules between fields (the loader, or `check` for a config built in Python, has checked
        the types and Literal choices)."""
        for name in ("iterations", "n_pixels", "d_h", "mlp_hidden", "pool_per_view", "usage_pixels",
                     "log_every", "ckpt_every"):
            if getattr(self, name) < 1:
                raise ParamError(f"{name}: must be >= 1, got {getattr(self, name)}")
        for name in ("lr", "lr_codebook"):
            v = getattr(self, name)
            if not (v > 0.0 and np.isfinite(v)):
                raise ParamError(f"{name}: must be a positive number, got {v}")
        if not (self.lambda_entropy >= 0.0 and np.isfinite(self.lambda_entropy)):
            raise ParamError(f"lambda_entropy: must be >= 0, got {self.lambda_entropy}")
        if self.ckpt_every % self.log_every:
            raise ParamError(f"ckpt_every: must be a multiple of log_every ({self.log_every}), got {self.ckpt_every}")


# ----------------------------------------------------------------------------------------------- data
@dataclass(frozen=True)
class Stage2Level:
    """The training pool of one level: LD value and feature row of P masked pixels."""

    name: str
    ld: np.ndarray    # float16 [P, d] rendered LD feature (stage 1, frozen) at the pixel
    row: np.ndarray   # int32 [P] row of the pixel's mask feature in Stage2Data.features (all >= 0)


@dataclass(frozen=True)
class Stage2Data:
    levels: tuple[Stage2Level, ...]
    features: np.ndarray   # float32 [R, D] unit CLIP feature table (rows of every (view, level, mask))
    codebook: np.ndarray   # float32 [Nc, D] structured codebook (k-means centroids), shared init for all levels

    def validate(self) -> None:
        """InputError naming the field when shapes, dtypes or indices disagree."""
        if self.features.ndim != 2 or self.features.dtype != np.float32:
            raise InputError(f"stage2 data: features must be float32 [R, D], got {self.features.dtype} "
                             f"{self.features.shape}")
        if self.codebook.ndim != 2 or self.codebook.shape[1] != self.features.shape[1]:
            raise InputError(f"stage2 data: codebook must be [Nc, {self.features.shape[1]}], got "
                             f"{self.codebook.shape}")
        if not self.levels:
            raise InputError("stage2 data: levels is empty")
        for lv in self.levels:
            where = f"stage2 data: level {lv.name!r}"
            if lv.ld.ndim != 2 or lv.row.shape != (lv.ld.shape[0],) or lv.ld.shape[0] == 0:
                raise InputError(f"{where}: ld must be [P>0, d] and row [P], got {lv.ld.shape} and {lv.row.shape}")
            if lv.row.min() < 0 or lv.row.max() >= self.features.shape[0]:
                raise InputError(f"{where}: row out of range [0, {self.features.shape[0]}) "
                                 f"(min {lv.row.min()}, max {lv.row.max()})")
            if not np.isfinite(lv.ld).all():
                raise InputError(f"{where}: ld has non-finite values")
        if not np.isfinite(self.features).all():
            raise InputError("stage2 data: features has non-finite values")

    @staticmethod
    def from_dense(names: list[str], ld_maps: list[np.ndarray], feat_index: list[np.ndarray], features: np.ndarray,
                   codebook: np.ndarray, pool_per_view: int, seed: int) -> "Stage2Data":
        """Build from dense per-level maps ld [V, H, W, d] and row index [V, H, W] (-1 none). Small scenes/tests."""
        levels = []
        for name, ld, fi in zip(names, ld_maps, feat_index, strict=True):
            b = PixelPoolBuilder(name, pool_per_view, seed)
            for v in range(ld.shape[0]):
                b.add_view(ld[v], fi[v])
            levels.append(b.finish())
        return Stage2Data(tuple(levels), np.ascontiguousarray(features, np.float32),
                          np.ascontiguousarray(codebook, np.float32))


class PixelPoolBuilder:
    """Streams views (one dense LD map at a time) into a pool of up to `per_view` masked pixels per view.

    The choice is uniform without replacement among the view's masked pixels (row >= 0), from a numpy Generator
    seeded by (seed, level name, view counter): the same views in the same order give the same pool.
    """

    def __init__(self, name: str, per_view: int, seed: int):
        self.name, self.per_view = name, int(per_view)
        self._rng = np.random.default_rng([int(seed), zlib.crc32(name.encode())])
        self._ld: list[np.ndarray] = []
        self._row: list[np.ndarray] = []

    def add_view(self, ld_map: np.ndarray | Tensor, feat_index: np.ndarray | Tensor) -> None:
        """ld_map [H, W, d] (numpy or torch, any device), feat_index int [H, W] (-1 = no mask)."""
        if tuple(feat_index.shape) != tuple(ld_map.shape[:2]):
            raise InputError(f"stage2 pool {self.name!r}: feat_index {tuple(feat_index.shape)} does not match "
                             f"ld map {tuple(ld_map.shape)}")
        if isinstance(feat_index, Tensor):
            fi = feat_index.reshape(-1)
            masked = torch.nonzero(fi >= 0).squeeze(1)                               # [n] ascending
            k = min(self.per_view, masked.numel())
            pick = np.sort(self._rng.choice(masked.numel(), size=k, replace=False))
            sel = masked[torch.from_numpy(pick).to(masked.device)]                   # [k]
            ld = ld_map.reshape(-1, ld_map.shape[-1])[sel].to(torch.float16).cpu().numpy()
            row = fi[sel].to(torch.int32).cpu().numpy()
        else:
            fi_np = np.asarray(feat_index).reshape(-1)
            masked_np = np.flatnonzero(fi_np >= 0)                                   # [n] ascending
            k = min(self.per_view, masked_np.size)
            sel_np = masked_np[np.sort(self._rng.choice(masked_np.size, size=k, replace=False))]
            ld = np.asarray(ld_map).reshape(-1, ld_map.shape[-1])[sel_np].astype(np.float16)
            row = fi_np[sel_np].astype(np.int32)
        self._ld.append(ld)
        self._row.append(row)

    def finish(self) -> Stage2Level:
        if not self._ld or sum(len(r) for r in self._row) == 0:
            raise InputError(f"stage2 pool {self.name!r}: no masked pixel in any view")
        return Stage2Level(self.name, np.concatenate(self._ld), np.concatenate(self._row))


@torch.no_grad()
def build_pools(gaussians: Mapping[str, Tensor], field: GaussianFeatureField | PerGaussianFeatures,
                levels: Sequence[str], Ks: Tensor, w2c: Tensor, width: int, height: int, rows: np.ndarray,
                train_views: Sequence[int], pool_per_view: int, seed: int, *, reference: bool = False
                ) -> list[Stage2Level]:
    """The stage-2 training pool of every level from the frozen stage 1: each training view's LD maps, streamed
    through one PixelPoolBuilder per level.

    Ks [V, 3, 3] and w2c [V, 4, 4] on the Gaussians' device, rows int [V, L, H, W] (supervision.row_index). The
    codes m_i do not depend on the view, so they are computed once ([N, L, d]) and each view is one raster call
    of all levels (`render_ld_levels`). reference=True renders every (view, level) with `render_ld` instead, the
    field MLP rerun each time (L x V field evaluations): the obvious path the tests compare the pools with.
    Both keep the settings stage 2 always rendered with, render_ld's defaults: semantic opacity, fp32 field."""
    builders = [PixelPoolBuilder(lv, pool_per_view, seed) for lv in levels]
    m = None if reference else gaussian_ld_features(gaussians, field)  # [N, L, d], once for every view
    with Progress(len(train_views), "stage2 render LD pools", unit="views") as prog:
        for v in train_views:
            K, vm = Ks[v:v + 1], w2c[v:v + 1]  # [1, 3, 3], [1, 4, 4]
            maps = None if reference else render_ld_levels(gaussians, m, K, vm, width, height)[0]  # [L, H, W, d]
            for li, b in enumerate(builders):
                ld = render_ld(gaussians, field, K, vm, width, height, li)[0] if reference else maps[li]  # [H, W, d]
                b.add_view(ld, torch.as_tensor(rows[v, li], device=Ks.device))
            prog.update(1)
    return [b.finish() for b in builders]


# -------------------------------------------------------------------------------------------- results
@dataclass(frozen=True)
class Curves:
    """Training curves; each point is the mean over the `log_every` iterations ending at `step`."""

    step: np.ndarray        # int64 [T] iterations completed
    loss: np.ndarray        # float64 [T]
    l_lang: np.ndarray      # float64 [T] (1 - cos) + L1
    l_entropy: np.ndarray   # float64 [T] attention entropy (0 for the mlp decoder)
    cos: np.ndarray         # float64 [T] mean cos(L, L_hat) of the batch


@dataclass(frozen=True)
class Stage2LevelResult:
    level: str
    state: DecoderState     # trained module incl. the trained codebook (state.arrays["codebook"])
    curves: Curves
    usage: np.ndarray       # int64 [Nc] argmax-A counts over `usage_pixels` pool pixels (mlp: nearest code by cos)
    final_cos: float        # mean cos(L, L_hat) over those pixels
    final_entropy: float    # mean attention entropy over those pixels (0 for mlp)
    work_done: int          # iterations run in this call (0 when fully resumed)


@dataclass(frozen=True)
class Stage2Result:
    levels: tuple[Stage2LevelResult, ...]

    @property
    def work_done(self) -> int:
        return sum(lv.work_done for lv in self.levels)


# ------------------------------------------------------------------------------------------- training
_TERMS = ("cos", "l1", "entropy")   # window columns 0..2 are these terms, 3 the loss


def config_hash(cfg: Stage2Config, seed: int, level: Stage2Level, features: np.ndarray, codebook: np.ndarray
                ) -> str:
    """What determines the trajectory: settings (not iterations / logging cadence), the seed and the exact data."""
    keep = {k: v for k, v in asdict(cfg).items() if k not in ("iterations", "log_every", "ckpt_every",
                                                              "usage_pixels", "cuda_graph")}
    keep["seed"] = seed
    h = hashlib.sha256(json.dumps({"v": CKPT_VERSION, "cfg": keep, "level": level.name}, sort_keys=True).encode())
    for a in (level.ld, level.row, features, codebook):
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(memoryview(np.ascontiguousarray(a).reshape(-1).view(np.uint8)))
    return h.hexdigest()[:16]


@torch.no_grad()
def centroid_init(ld: Tensor, target: Tensor, codebook: Tensor, top: int = 16) -> tuple[Tensor, float]:
    """The LD centre of every codebook entry and the within-cluster variance per LD dimension, from the pool.

    ld [P, d] rendered LD pixels, target [P, D] their CLIP features, codebook [Nc, D]. Each pixel belongs to the
    entry its target is most cosine-similar to (the k-means assignment); an entry's centre is the mean LD of its
    pixels (an entry no pixel belongs to: of the `top` pixels most similar to it). sigma2 = mean squared distance
    to the own centre / d, floored at 1e-6 of the centres' spread.
    """
    sim = F.normalize(target.float(), dim=-1) @ F.normalize(codebook.float(), dim=-1).T  # [P, Nc]
    own = sim.argmax(dim=1)                                                          # [P]
    nc, d = codebook.shape[0], ld.shape[1]
    x = ld.float()
    sums = torch.zeros(nc, d, dtype=torch.float64, device=ld.device).index_add_(0, own, x.double())
    cnt = torch.bincount(own, minlength=nc)                                          # [Nc]
    centers = (sums / cnt.clamp_min(1)[:, None]).float()                             # [Nc, d]
    for j in (cnt == 0).nonzero()[:, 0].tolist():
        centers[j] = x[sim[:, j].topk(min(top, x.shape[0])).indices].mean(0)
    within = float(((x - centers[own]) ** 2).sum(1).mean()) / d
    spread = float(((centers - centers.mean(0)) ** 2).sum(1).mean()) / d
    return centers, max(within, 1e-6 * spread, 1e-12)


def _optimizer(module: Decoder, cfg: Stage2Config, device: torch.device, capturable: bool = False
               ) -> torch.optim.Adam:
    return torch.optim.Adam(module.param_groups(cfg), fused=device.type == "cuda", capturable=capturable)


class _Iteration:
    """One training iteration: sample B pool pixels, losses, backward, Adam; its terms land in `stats`.

    Why a CUDA graph: the iteration is dozens of small kernels on [B, D] tensors, so eagerly the host's launches
    outrun the GPU's work (H100, bench/query: 4.19 ms per eager iteration, 1.60 ms replayed). On CUDA
    (cfg.cuda_graph) the first `warmup` calls run eagerly on a side stream (real iterations, as the CUDA-graph
    recipe wants), then one iteration is captured and every later call replays it. The pixel sampler's generator is registered with the graph, so each replay draws fresh
    pixels and `gen.get_state()` stays the resumable state. Any failure to capture falls back to eager calls."""

    def __init__(self, module: Decoder, opt: torch.optim.Optimizer, ld: Tensor, row: Tensor, feats: Tensor,
                 gen: torch.Generator, n_pixels: int, lam: float, use_graph: bool, warmup: int = 3):
        self.module, self.opt, self.ld, self.row, self.feats, self.gen = module, opt, ld, row, feats, gen
        self.B, self.lam, self.warmup = n_pixels, lam, warmup
        self.feat_norm = feats.norm(dim=1)  # [R] |L| of every feature row, once (rows are fixed targets)
        self.stats = torch.zeros(5, dtype=torch.float64, device=ld.device)  # [cos l1 ent loss cosval]
        self.graph: torch.cuda.CUDAGraph | None = None
        self.use_graph = use_graph and ld.device.type == "cuda"
        self.calls = 0
        self.stream = torch.cuda.Stream(ld.device) if self.use_graph else None

    def _body(self) -> None:
        idx = torch.randint(self.ld.shape[0], (self.B,), generator=self.gen, device=self.ld.device)  # [B]
        m = self.ld[idx].float()                                                        # [B, d]
        rows = self.row[idx].long()                                                     # [B]
        target = self.feats[rows]                                                       # [B, D]
        one_minus_cos, l1, ent, _ = _losses_fast(self.module, m, target, self.feat_norm[rows])
        loss = one_minus_cos + l1 + self.lam * ent
        loss.backward()
        self.opt.step()
        self.stats.copy_(torch.stack([one_minus_cos, l1, ent, loss, 1.0 - one_minus_cos]).detach().double())

    def __call__(self) -> Tensor:
        self.calls += 1
        if self.graph is not None:
            self.graph.replay()
            return self.stats
        if not self.use_graph:
            self.opt.zero_grad(set_to_none=True)
            self._body()
            return self.stats
        cur = torch.cuda.current_stream(self.ld.device)
        self.stream.wait_stream(cur)
        with torch.cuda.stream(self.stream):
            self.opt.zero_grad(set_to_none=True)
            self._body()
        cur.wait_stream(self.stream)
        if self.calls >= self.warmup:
            self._capture()
        return self.stats

    def _capture(self) -> None:
        try:
            g = torch.cuda.CUDAGraph()
            g.register_generator_state(self.gen)
            self.opt.zero_grad(set_to_none=True)
            with torch.cuda.graph(g):
                self._body()
            self.graph = g
        except Exception as e:  # an unsupported op or driver: same results, eagerly
            log(f"stage2: CUDA graph capture failed ({type(e).__name__}: {str(e)[:160]}); running eagerly")
            self.use_graph, self.graph = False, None
            torch.cuda.synchronize(self.ld.device)


def _losses(module: Decoder, m: Tensor, target: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
    """Per-batch terms (1 - cos) mean, L1 mean over channels, entropy; and A. The obvious reference of
    `_losses_fast`."""
    pred, attn = module(m)                                                          # [B, D], [B, Nc]
    one_minus_cos = 1.0 - F.cosine_similarity(pred, target, dim=-1).mean()
    l1 = (pred - target).abs().mean()
    ent = attention_entropy(attn) if attn is not None else pred.new_zeros(())
    return one_minus_cos, l1, ent, attn


def _losses_fast(module: Decoder, m: Tensor, target: Tensor, target_norm: Tensor
                 ) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
    """`_losses` with fewer passes over the [B, D] tensors, which bound a CUDA-graphed iteration (profile in
    BENCHMARKS.md): |L_hat|^2 = A G A^T from the [Nc, Nc] Gram matrix of V instead of a norm over D, |L| from the
    precomputed row norms (target_norm [B]), so the cosine costs one [B, D] dot product; the same eps rule as
    F.cosine_similarity (x.y / sqrt(max(|x|^2 |y|^2, eps^2)), eps = 1e-8)."""
    if not isinstance(module, CodebookAttention):
        return _losses(module, m, target)
    attn = module.attention(m)                                                      # [B, Nc]
    values = module.values()                                                        # [Nc, D]
    pred = attn @ values                                                            # [B, D]
    n2 = ((attn @ (values @ values.T)) * attn).sum(dim=-1)                          # [B] = |L_hat|^2
    dot = torch.linalg.vecdot(pred, target)                                         # [B]
    cos = dot * torch.rsqrt(torch.clamp_min(n2 * target_norm.square(), 1e-16))      # [B]
    one_minus_cos = 1.0 - cos.mean()
    l1 = F.l1_loss(pred, target)
    return one_minus_cos, l1, attention_entropy(attn), attn


def _train_level(li: int, level: Stage2Level, feats: Tensor, codebook: np.ndarray, cfg: Stage2Config,
                 seed: int, device: torch.device, ckpt_dir: Path | None, hashes: str) -> Stage2LevelResult:
    """One level's decoder; `seed` is this level's (train_stage2: the run's seed + 1009 x level index)."""
    d, D = level.ld.shape[1], feats.shape[1]
    module = DECODERS[cfg.decoder].for_stage2(cfg, d, D, codebook, seed).to(device).train()
    ld = torch.from_numpy(level.ld).to(device)                                     # [P, d] fp16
    row = torch.from_numpy(level.row).to(device)                                   # [P] int32
    if isinstance(module, CodebookAttention) and cfg.attention_init == "centroids":
        centers, sigma2 = centroid_init(ld, feats[row.long()], module.codebook.detach())
        module.init_nearest_centroid(centers, sigma2)
    graphed = cfg.cuda_graph and device.type == "cuda"
    opt = _optimizer(module, cfg, device, capturable=graphed)
    gen = torch.Generator(device=device).manual_seed(seed)
    step, curve_rows = 0, []
    ckpt = ckpt_dir / f"stage2_{level.name}.pt" if ckpt_dir is not None else None
    st = load_checkpoint(ckpt, hashes, f"[stage2:{level.name}]") if ckpt is not None else None
    if st is not None:
        if int(st["step"]) > cfg.iterations:
            log(f"[stage2:{level.name}] checkpoint {ckpt} is past {cfg.iterations} iterations: starting fresh")
        else:
            module.load_state_dict(st["module"])
            opt.load_state_dict(st["optim"])
            gen.set_state(st["rng"])
            step, curve_rows = int(st["step"]), [r for r in st["curves"].tolist()]
            log(f"[stage2:{level.name}] resumed from {ckpt} at iteration {step}")

    B, lam = cfg.n_pixels, cfg.lambda_entropy
    window = torch.zeros(cfg.log_every, 5, dtype=torch.float64, device=device)     # [n, cos l1 ent loss cosval]
    w0, wn, start = step, 0, step

    def flush(end: int) -> None:
        nonlocal wn, w0
        w = window[:wn].cpu()
        bad = ~torch.isfinite(w[:, :4])
        if bool(bad.any()):
            r = int(bad.any(dim=1).nonzero()[0])
            t = int(bad[r, :3].nonzero()[0]) if bool(bad[r, :3].any()) else 0
            raise TrainingError(f"stage2 level {level.name!r}: non-finite loss at iteration {w0 + r + 1} "
                                f"(term: {_TERMS[t]})")
        mean = w.mean(dim=0)
        curve_rows.append([float(end), float(mean[3]), float(mean[0] + mean[1]), float(mean[2]), float(mean[4])])
        wn, w0 = 0, end

    iteration = _Iteration(module, opt, ld, row, feats, gen, B, lam, graphed)
    with Progress(cfg.iterations - step, f"stage2:{level.name}") as prog:
        for it in range(step, cfg.iterations):
            window[wn] = iteration()                                                 # [5] this iteration's terms
            wn += 1
            done = it + 1
            if done % cfg.log_every == 0 or done == cfg.iterations:
                flush(done)
                prog.update(done - prog.n - start, loss=curve_rows[-1][1], cos=curve_rows[-1][4])
            if ckpt is not None and (done % cfg.ckpt_every == 0 or done == cfg.iterations):
                save_checkpoint(ckpt, hashes, {
                    "step": done, "module": {k: v.detach().cpu() for k, v in module.state_dict().items()},
                    "optim": _cpu_state(opt.state_dict()), "rng": gen.get_state(),
                    "curves": torch.tensor(curve_rows, dtype=torch.float64).reshape(-1, 5)}, "stage-2 checkpoint")

    module.eval()
    usage, final_cos, final_ent = _usage(module, ld, row, feats, codebook, cfg, seed)
    c = np.asarray(curve_rows, dtype=np.float64).reshape(-1, 5)
    curves = Curves(c[:, 0].astype(np.int64), c[:, 1], c[:, 2], c[:, 3], c[:, 4])
    return Stage2LevelResult(level.name, DecoderState.from_module(module), curves, usage, final_cos, final_ent,
                             cfg.iterations - start)


def _cpu_state(obj):  # optimizer state_dict with tensors on the CPU (checkpoints load on any device)
    if isinstance(obj, Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: _cpu_state(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_cpu_state(v) for v in obj]
    return obj


@torch.no_grad()
def _usage(module: Decoder, ld: Tensor, row: Tensor, feats: Tensor, codebook: np.ndarray, cfg: Stage2Config,
           seed: int) -> tuple[np.ndarray, float, float]:
    """Codebook usage (argmax A) and mean cos / entropy over a seeded sample of the pool."""
    n_codes = codebook.shape[0]
    g = torch.Generator(device=ld.device).manual_seed(seed + 1)
    n = min(cfg.usage_pixels, ld.shape[0])
    idx = torch.randperm(ld.shape[0], generator=g, device=ld.device)[:n]           # [n]
    counts = torch.zeros(n_codes, dtype=torch.int64, device=ld.device)
    cos_sum, ent_sum = 0.0, 0.0
    vals = F.normalize(torch.from_numpy(codebook).to(ld.device), dim=-1)           # [Nc, D] (mlp usage only)
    for a in range(0, n, 65536):
        sel = idx[a:a + 65536]
        pred, attn = module(ld[sel].float())                                         # [b, D], [b, Nc]
        target = feats[row[sel].long()]
        cos_sum += float(F.cosine_similarity(pred, target, dim=-1).sum())
        if attn is not None:
            ent_sum += float(attention_entropy(attn)) * sel.numel()
            code = attn.argmax(dim=-1)
        else:
            code = (F.normalize(pred, dim=-1) @ vals.T).argmax(dim=-1)
        counts += torch.bincount(code, minlength=n_codes)
    return counts.cpu().numpy(), cos_sum / n, ent_sum / n


def train_stage2(data: Stage2Data, cfg: Stage2Config, device: str | torch.device = "cpu",
                 ckpt_dir: str | Path | None = None, *, seed: int = 0) -> Stage2Result:
    """Train one decoder per level (levels in order, each with seed `seed` + 1009 * index)."""
    cfg = check(cfg, "stage2")
    data.validate()
    device = torch.device(device)
    feats = torch.from_numpy(data.features).to(device)                              # [R, D]
    out = []
    for li, level in enumerate(data.levels):
        h = config_hash(cfg, seed, level, data.features, data.codebook)
        out.append(_train_level(li, level, feats, data.codebook, cfg, seed + 1009 * li, device,
                                Path(ckpt_dir) if ckpt_dir is not None else None, h))
    return Stage2Result(tuple(out))
