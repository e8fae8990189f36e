"""Densification for stage 1: gsplat's DefaultStrategy (plain PyTorch: only `gsplat.strategy` is imported, which
never loads gsplat's CUDA backend, so it runs on CPU too), with the 3DGS opacity reset restored.

gsplat 1.5.3 writes `if step % self.reset_every == 0 & step > 0:`; `&` binds tighter than the comparisons, so
this is `(step % reset_every == 0) and (0 > 0)` -- never true: opacities are never reset (fixed upstream in
nerfstudio-project/gsplat PR #776, see issue #797). `Stage1Strategy(fix_opacity_reset=True)` performs the reset
the original 3DGS does. The reset is idempotent (clamp + zeroed Adam moments), so should an upgraded gsplat
also reset, doing it twice changes nothing.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from gsplat.strategy import DefaultStrategy
from gsplat.strategy.ops import reset_opa

from pipeline.train.stage1_config import DensifyConfig


@dataclass
class Stage1Strategy(DefaultStrategy):
    fix_opacity_reset: bool = True

    def step_post_backward(self, params, optimizers, state, step, info, packed=False):  # noqa: D102
        super().step_post_backward(params, optimizers, state, step, info, packed=packed)
        if self.fix_opacity_reset and 0 < step < self.refine_stop_iter and step % self.reset_every == 0:
            reset_opa(params=params, optimizers=optimizers, state=state, value=self.prune_opa * 2.0)


def make_strategy(cfg: DensifyConfig) -> Stage1Strategy:
    """The strategy of `stage1.densify`, whose fields are DefaultStrategy's (plus fix_opacity_reset)."""
    return Stage1Strategy(**asdict(cfg), verbose=False)


def strategy_state_to_tensors(state: dict) -> dict:
    """The strategy's running state as checkpointable values (tensors, floats, None)."""
    return {k: (v.detach().clone() if isinstance(v, torch.Tensor) else v) for k, v in state.items()}


def strategy_state_from_tensors(saved: dict, device: torch.device) -> dict:
    return {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in saved.items()}
