"""The stage-1 optimisation state and one training iteration (the loop, checkpoints and eval live in stage1.py).

Iteration `step` (0-based), following gsplat's simple_trainer:
  1. the batch: `schedule.batch_size` training views from a seeded per-epoch permutation (a pure function
     of (seed, step), so a resumed run sees the same views);
  2. RGB render with SH degree min(step // sh_degree_interval, sh_degree); L_pho = 0.8 L1 + 0.2 D-SSIM;
  3. from `schedule.feature_start` on: the field predicts m_i for ONE level (chosen per step from (seed, step)), which is
     rasterized with sigmoid(sem_opacities) on a black background. One level per step keeps the second
     rasterization at d channels (the render cost grows with channels, see reference/gpu_floors.md) while
     every level is still trained in expectation. L_LD against codes[ld_index[view, level]] on pixels that
     have a mask; loss = L_pho + lambda_LD L_LD;
  4. backward, Adam steps (one optimizer per Gaussian tensor, as DefaultStrategy requires), means lr decay,
     then densification until `densify.refine_stop_iter` (duplicate/split/prune/reset act on every tensor of the
     ParameterDict, sem_opacities included, and on their Adam moments).
Ablation switches (cfg.ablation; defaults = the full method, whose computation they leave untouched):
  ld_supervision = "contrastive": step 3's L_LD is replaced by `mask_contrastive_loss` over
     `contrastive_pixels` pixels of the rendered map (sampled uniformly with replacement by a generator seeded
     from (seed, step); pixels without a mask dropped), positives = same ld_index row (same SAM mask of that
     view and level); the PCA codes are never read (ld_cos is then not computed during training);
  feature_source = "per_gaussian": m_i is a learnable `ld_features` [N, L, d] tensor in the ParameterDict
     (own Adam, lr ld_features_lr; initialised N(0, 0.1^2) from the init generator) instead of the field;
  semantic_opacity = False: step 3 rasterizes with sigmoid(opacities); sem_opacities is frozen (no optimizer,
     no gradient) and the result stores a copy of the opacities in its place, so every later render of the
     stored model (stage 2, queries) uses the appearance opacity too.
Non-finite losses raise TrainingError naming the iteration and the term. On CPU that is checked every step;
on CUDA the first bad iteration is recorded in device tensors and checked at log/checkpoint steps, so the
loop itself never waits for the GPU (gsplat's DefaultStrategy still syncs inside its own state update).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from pipeline.core.errors import TrainingError
from pipeline.models.field import GaussianFeatureField, PerGaussianFeatures
from pipeline.models.gaussians import init_gaussians, initial_points, param_keys, scene_scale_from_cameras
from pipeline.render.scene import render_joint, render_ld, render_rgb
from pipeline.train.losses import ld_loss_terms, mask_contrastive_loss, photometric_loss, psnr, sem_alpha_loss
from pipeline.train.stage1_config import Stage1Config, Stage1Data
from pipeline.train.stage1_strategy import make_strategy, strategy_state_from_tensors, strategy_state_to_tensors

LOSS_TERMS = ("l_pho", "l_ld")


@dataclass
class StepStats:
    """Losses of one iteration, as (detached) tensors; converted to floats only at log steps."""

    loss: torch.Tensor
    l_pho: torch.Tensor
    l_ld: torch.Tensor | None
    psnr: torch.Tensor
    ld_cos: torch.Tensor | None


def _lr(cfg: Stage1Config, key: str, scene_scale: float) -> float:
    a = cfg.appearance
    base = {"means": a.means_lr * scene_scale, "scales": a.scales_lr, "quats": a.quats_lr,
            "opacities": a.opacities_lr, "sh0": a.sh0_lr, "shN": a.shN_lr,
            "sem_opacities": cfg.field.sem_opacities_lr, "ld_features": cfg.ablation.ld_features_lr}[key]
    return base * math.sqrt(cfg.schedule.batch_size)  # gsplat's batch-size scaling


class Stage1Trainer:
    """Gaussians + field + optimizers + densification state for one stage-1 run."""

    def __init__(self, data: Stage1Data, cfg: Stage1Config, device: torch.device, backend: str = "auto", *,
                 seed: int = 0):
        self.cfg, self.device, self.backend, self.seed = cfg, torch.device(device), backend, seed
        self.V, self.H, self.W = data.images.shape[:3]
        dev = self.device
        self.images = torch.from_numpy(np.ascontiguousarray(data.images)).to(dev)  # uint8 [V, H, W, 3]
        self.Ks = torch.as_tensor(np.asarray(data.K, np.float32)).to(dev)  # [V, 3, 3]
        self.w2c = torch.as_tensor(np.asarray(data.w2c, np.float32)).to(dev)  # [V, 4, 4]
        self.ld_index = torch.from_numpy(np.ascontiguousarray(data.ld_index)).to(dev)  # int32 [V, L, H, W]
        self.codes = torch.from_numpy(np.ascontiguousarray(data.codes)).to(dev)  # [R, d]
        self.covered = (self.ld_index >= 0).any(dim=1)  # bool [V, H, W]: some mask at some level
        self.train_idx = np.asarray(data.train_idx, np.int64)
        self.eval_idx = np.asarray(data.eval_idx, np.int64)
        self.scene_scale = scene_scale_from_cameras(np.asarray(data.w2c))
        self._perms: dict[int, np.ndarray] = {}
        # the whole view schedule, on the device: indexing it per step needs no host->device copy (sync)
        self.schedule = torch.as_tensor(np.stack([self.views_for_step(s) for s in range(cfg.schedule.iterations)]),
                                        device=dev)  # [iterations, B]

        gen = torch.Generator().manual_seed(seed)
        a, f = cfg.appearance, cfg.field
        near, far = (x * self.scene_scale for x in a.random_init_depth)
        xyz, rgb = initial_points(data.points_xyz, data.points_rgb, data.K, data.w2c, self.W, self.H,
                                  a.random_init_points, (near, far), gen, frozen=a.frozen_points)
        self.params = init_gaussians(xyz, rgb, sh_degree=a.sh_degree, init_opacity=a.init_opacity,
                                     init_sem_opacity=f.init_sem_opacity, init_scale=a.init_scale,
                                     frozen_means=a.frozen_points, scale_fallback=0.01 * self.scene_scale,
                                     device=dev)
        if cfg.ablation.feature_source == "per_gaussian":
            ld = 0.1 * torch.randn(len(xyz), len(f.levels), f.ld_dim, generator=gen)  # [N, L, d]
            self.params["ld_features"] = torch.nn.Parameter(ld.to(dev))
            self.field = PerGaussianFeatures(len(f.levels), f.ld_dim).to(dev)
        else:
            self.field = GaussianFeatureField(f.pe_freqs, f.width, f.layers, len(f.levels), f.ld_dim,
                                              contract=f.contract).to(dev)
        if not cfg.ablation.semantic_opacity:
            self.params["sem_opacities"].requires_grad_(False)
        self._build_optimizers()
        self.strategy = None if a.frozen_points else make_strategy(cfg.densify)
        self.strategy_state: dict = {}
        if self.strategy is not None:
            self.strategy.check_sanity(self.params, self.optimizers)
            self.strategy_state = self.strategy.initialize_state(scene_scale=self.scene_scale)
        self.first_bad = torch.full((len(LOSS_TERMS),), -1, dtype=torch.int64, device=dev)

    # ----- optimisers -----------------------------------------------------------------------------------
    def _adam(self, params: list[torch.nn.Parameter], lr: float, name: str) -> torch.optim.Adam:
        bs = self.cfg.schedule.batch_size
        return torch.optim.Adam([{"params": params, "lr": lr, "name": name}], eps=1e-15 / math.sqrt(bs),
                                betas=(1 - bs * (1 - 0.9), 1 - bs * (1 - 0.999)),
                                fused=self.device.type == "cuda")

    def _build_optimizers(self) -> None:
        self.optimizers = {k: self._adam([self.params[k]], _lr(self.cfg, k, self.scene_scale), k)
                           for k in param_keys(self.params) if self.params[k].requires_grad}
        fp = list(self.field.parameters())  # none for PerGaussianFeatures
        self.field_optimizer = torch.optim.Adam(fp, lr=self.cfg.field.lr) if fp else None
        self.scheduler = None
        if "means" in self.optimizers:
            gamma = self.cfg.appearance.means_lr_final ** (1.0 / self.cfg.schedule.iterations)
            self.scheduler = torch.optim.lr_scheduler.ExponentialLR(self.optimizers["means"], gamma=gamma)

    # ----- schedules (pure functions of seed and step) ----------------------------------------------------
    def _perm(self, epoch: int) -> np.ndarray:
        if epoch not in self._perms:
            if len(self._perms) > 4:
                self._perms.clear()
            rng = np.random.default_rng([self.seed, 7, epoch])
            self._perms[epoch] = self.train_idx[rng.permutation(len(self.train_idx))]
        return self._perms[epoch]

    def views_for_step(self, step: int) -> np.ndarray:
        """The batch of view indices for `step`: consecutive entries of per-epoch seeded permutations."""
        T, B = len(self.train_idx), self.cfg.schedule.batch_size
        pos = step * B + np.arange(B)
        return np.array([self._perm(int(p // T))[p % T] for p in pos], np.int64)

    def level_for_step(self, step: int) -> int:
        """Index (into cfg.field.levels) of the level rendered at `step`."""
        return int(np.random.default_rng([self.seed, 11, step]).integers(len(self.cfg.field.levels)))

    # ----- one iteration ----------------------------------------------------------------------------------
    def render_rgb(self, cams: torch.Tensor, sh_degree: int) -> tuple[torch.Tensor, dict]:
        a = self.cfg.appearance
        return render_rgb(self.params, self.Ks[cams], self.w2c[cams], self.W, self.H, sh_degree,
                          near_plane=a.near_plane, far_plane=a.far_plane, backend=self.backend,
                          absgrad=self.cfg.densify.absgrad)  # [C, H, W, 3], info

    def render_ld(self, cams: torch.Tensor, level: int, with_alpha: bool = False):
        a = self.cfg.appearance
        return render_ld(self.params, self.field, self.Ks[cams], self.w2c[cams], self.W, self.H, level,
                         near_plane=a.near_plane, far_plane=a.far_plane, backend=self.backend,
                         bf16=self.cfg.field.bf16, semantic_opacity=self.cfg.ablation.semantic_opacity,
                         visible_only=self.field_visible_only, with_alpha=with_alpha)  # [C, H, W, d] (+ alpha)

    @property
    def field_visible_only(self) -> bool | None:
        """render_ld's visible_only: None (auto, by device), or the configured choice."""
        return {"auto": None, "always": True, "never": False}[self.cfg.field.visible_only]

    def ld_target(self, cams: torch.Tensor, level: int) -> tuple[torch.Tensor, torch.Tensor]:
        idx = self.ld_index[cams, level].long()  # [C, H, W]
        valid = idx >= 0
        return self.codes[idx.clamp_min(0)], valid  # [C, H, W, d], [C, H, W]

    def contrastive_term(self, sem: torch.Tensor, cams: torch.Tensor, level: int, step: int) -> torch.Tensor:
        """The "w/o LD supervision" term on `contrastive_pixels` pixels of the rendered map sem [C, H, W, d]."""
        ids = self.ld_index[cams, level].reshape(-1).long()  # [C*H*W] mask rows (identity only)
        g = torch.Generator(device=self.device).manual_seed(int(np.random.default_rng(
            [self.seed, 13, step]).integers(2 ** 62)))
        pick = torch.randint(0, ids.numel(), (self.cfg.ablation.contrastive_pixels,), generator=g,
                             device=self.device)  # [P]
        feats = sem.reshape(-1, sem.shape[-1])[pick]  # [P, d]
        sel = ids[pick]  # [P]
        return mask_contrastive_loss(feats, sel, sel >= 0, self.cfg.ablation.contrastive_temperature)

    def _check(self, step: int, term: int, value: torch.Tensor) -> None:
        bad = ~torch.isfinite(value)
        if self.device.type == "cpu":
            if bool(bad):
                raise TrainingError(f"stage1: loss term {LOSS_TERMS[term]} is not finite ({value.item()}) "
                                    f"at iteration {step}")
            return
        fb = self.first_bad[term]
        self.first_bad[term] = torch.where(bad & (fb < 0), torch.full_like(fb, step), fb)

    def raise_if_diverged(self) -> None:
        """Raise TrainingError for the earliest recorded non-finite term (syncs; call at log/ckpt steps)."""
        fb = self.first_bad.tolist()
        hits = [(s, i) for i, s in enumerate(fb) if s >= 0]
        if hits:
            s, i = min(hits)
            raise TrainingError(f"stage1: loss term {LOSS_TERMS[i]} is not finite at iteration {s}")

    def train_step(self, step: int) -> StepStats:
        cfg, a, f, ab = self.cfg, self.cfg.appearance, self.cfg.field, self.cfg.ablation
        cams = self.schedule[step]  # [B] view indices (== views_for_step(step))
        gt = self.images[cams].float() / 255.0  # [B, H, W, 3]
        sh_degree = min(step // a.sh_degree_interval, a.sh_degree)
        densify = self.strategy is not None and step < cfg.densify.refine_stop_iter
        joint = step >= cfg.schedule.feature_start
        if joint and step == cfg.schedule.feature_start:
            self.field.set_bounds(self.params["means"])
            if f.sem_opacity_start == "appearance" and ab.semantic_opacity:
                # the joint phase starts with every surface semantically as opaque as it looks, so L_LD
                # reaches the field on every visible Gaussian; from 0.1, small objects' Gaussians stayed
                # transparent (their neighbours drew their pixels) and their m_i were never learned
                with torch.no_grad():
                    self.params["sem_opacities"].copy_(self.params["opacities"])
        level = self.level_for_step(step) if joint else None
        fused = joint and f.joint_render == "fused" and not densify
        if fused:  # one pass for both (render/fused.py); [B, H, W, 3], info, [B, H, W, d], [B, H, W, 1]
            render, info, sem, sem_alpha = render_joint(
                self.params, self.field, self.Ks[cams], self.w2c[cams], self.W, self.H, level, sh_degree,
                near_plane=a.near_plane, far_plane=a.far_plane, bf16=f.bf16,
                semantic_opacity=ab.semantic_opacity)  # fmt: skip
        else:
            render, info = self.render_rgb(cams, sh_degree)
        if densify:
            self.strategy.step_pre_backward(self.params, self.optimizers, self.strategy_state, step, info)
        l_pho = photometric_loss(render, gt, a.ssim_lambda)
        self._check(step, 0, l_pho)
        loss = l_pho
        l_ld = ld_cos = None
        if joint:
            if not fused:
                sem, sem_alpha = self.render_ld(cams, level, with_alpha=True)  # [B, H, W, d], [B, H, W, 1]
            if ab.ld_supervision == "contrastive":
                l_ld = self.contrastive_term(sem, cams, level, step)
            else:
                target, valid = self.ld_target(cams, level)
                l_ld, ld_cos = ld_loss_terms(sem, target, valid)
            self._check(step, 1, l_ld)
            loss = loss + f.lambda_ld * l_ld
            if f.lambda_sem_alpha > 0 and ab.semantic_opacity:
                # semantic coverage: alpha_s -> 1 where a mask says "an object is here", -> 0 where none does, so a
                # Gaussian's semantic opacity means "belongs to a segmented object" and unmasked pixels (and the
                # Gaussians that only draw there) carry no language at query time
                loss = loss + f.lambda_sem_alpha * sem_alpha_loss(sem_alpha, self.covered[cams])
        loss.backward()
        for opt in self.optimizers.values():
            opt.step()
            opt.zero_grad(set_to_none=True)
        if joint and self.field_optimizer is not None:
            self.field_optimizer.step()
            self.field_optimizer.zero_grad(set_to_none=True)
        if self.scheduler is not None:
            self.scheduler.step()
        if densify:
            self.strategy.step_post_backward(self.params, self.optimizers, self.strategy_state, step, info,
                                             packed=False)
        detach = (lambda t: None if t is None else t.detach())  # noqa: E731
        return StepStats(loss.detach(), l_pho.detach(), detach(l_ld), psnr(render.detach(), gt),
                         detach(ld_cos))

    # ----- checkpoint state -------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "gaussians": {k: self.params[k].detach().clone() for k in param_keys(self.params)},
            "field": {k: v.clone() for k, v in self.field.state_dict().items()},
            "optimizers": {k: o.state_dict() for k, o in self.optimizers.items()},
            "field_optimizer": None if self.field_optimizer is None else self.field_optimizer.state_dict(),
            "scheduler": None if self.scheduler is None else self.scheduler.state_dict(),
            "strategy_state": strategy_state_to_tensors(self.strategy_state),
            "first_bad": self.first_bad.clone(),
        }

    def load_state_dict(self, sd: dict) -> None:
        """Restore a `state_dict()`: the Gaussian count may differ from the fresh init (densification), so the
        ParameterDict and its optimizers are rebuilt around the saved tensors before their states load."""
        frozen = {k for k in param_keys(self.params) if not self.params[k].requires_grad}
        self.params = torch.nn.ParameterDict({
            k: torch.nn.Parameter(sd["gaussians"][k].to(self.device), requires_grad=k not in frozen)
            for k in param_keys(sd["gaussians"])})
        self.field.load_state_dict(sd["field"])
        self._build_optimizers()
        for k, o in self.optimizers.items():
            o.load_state_dict(sd["optimizers"][k])
        if self.field_optimizer is not None:
            self.field_optimizer.load_state_dict(sd["field_optimizer"])
        if self.scheduler is not None and sd["scheduler"] is not None:
            self.scheduler.load_state_dict(sd["scheduler"])
        self.strategy_state = strategy_state_from_tensors(sd["strategy_state"], self.device)
        self.first_bad = sd["first_bad"].to(self.device)

    @property
    def n_gaussians(self) -> int:
        return int(self.params["means"].shape[0])
