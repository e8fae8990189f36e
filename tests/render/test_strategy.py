"""gsplat's DefaultStrategy runs on the torch backend's info on CPU and really grows and prunes."""

from __future__ import annotations

import pytest
import torch

from pipeline.render import rasterize
from pipeline.render.testing import random_scene

gsplat_strategy = pytest.importorskip("gsplat.strategy")


def _params(n: int):
    s = random_scene(n, seed=21, scale_range=(0.005, 0.4), opacity_range=(0.005, 0.9))
    params = torch.nn.ParameterDict(
        {
            "means": torch.nn.Parameter(s.means.clone()),
            "scales": torch.nn.Parameter(torch.log(s.scales)),
            "quats": torch.nn.Parameter(s.quats.clone()),
            "opacities": torch.nn.Parameter(torch.logit(s.opacities)),
            "colors": torch.nn.Parameter(s.colors.clone()),
        }
    )
    optimizers = {k: torch.optim.Adam([p], lr=1e-3) for k, p in params.items()}
    return s, params, optimizers


def _render(s, params):
    return rasterize(
        params["means"], params["quats"], torch.exp(params["scales"]), torch.sigmoid(params["opacities"]),
        params["colors"], s.viewmats, s.Ks, s.width, s.height, backgrounds=s.backgrounds,
    )  # fmt: skip


def test_default_strategy_grows_and_prunes_on_torch_info() -> None:
    n = 120
    s, params, optimizers = _params(n)
    strategy = gsplat_strategy.DefaultStrategy(
        refine_start_iter=0, refine_every=1, reset_every=10**6, grow_grad2d=1e-6, grow_scale3d=0.05, prune_opa=0.1
    )
    strategy.check_sanity(params, optimizers)
    state = strategy.initialize_state(scene_scale=1.0)
    target = torch.rand(1, s.height, s.width, 3, generator=torch.Generator().manual_seed(0))

    img, alpha, info = _render(s, params)
    strategy.step_pre_backward(params, optimizers, state, 1, info)
    ((img - target) ** 2).mean().backward()
    # what _update_state / _grow_gs / _prune_gs will decide, computed independently from our info
    grads = info["means2d"].grad.clone()
    grads[..., 0] *= s.width / 2.0
    grads[..., 1] *= s.height / 2.0
    visible = (info["radii"] > 0).all(-1)[0]
    gnorm = torch.where(visible, grads[0].norm(dim=-1), torch.zeros(n))
    high = gnorm > 1e-6
    small = torch.exp(params["scales"]).max(-1).values <= 0.05
    n_dup, n_split = int((high & small).sum()), int((high & ~small).sum())
    low_opa = torch.sigmoid(params["opacities"]) < 0.1
    assert n_dup > 0 and n_split > 0 and low_opa.sum() > 0 and visible.sum() < n
    # duplicates copy opacity; split children keep it too; pruning then removes every low-opacity copy
    n_low_after = int(low_opa.sum() + (low_opa & high & small).sum() + (low_opa & high & ~small).sum())
    expected = n + n_dup + n_split - n_low_after

    strategy.step_post_backward(params, optimizers, state, 1, info)
    assert len(params["means"]) == expected
    assert {len(p) for p in params.values()} == {expected}

    # and the grown scene still renders and back-propagates
    img, alpha, info = _render(s, params)
    strategy.step_pre_backward(params, optimizers, state, 2, info)
    ((img - target) ** 2).mean().backward()
    assert info["means2d"].grad.shape == (1, expected, 2)
    assert torch.isfinite(params["means"].grad).all()
    for opt in optimizers.values():
        opt.step()  # the optimizers were re-pointed at the new parameters
    assert all(len(o.state[o.param_groups[0]["params"][0]]["exp_avg"]) == expected for o in optimizers.values())
