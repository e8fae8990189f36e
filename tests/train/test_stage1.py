from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import pipeline.train.stage1_trainer as trainer_mod
from pipeline.core.errors import InputError, ParamError, TrainingError
from pipeline.models.gaussians import GAUSSIAN_KEYS
from pipeline.train.stage1 import Stage1Config, Stage1Trainer, train_stage1
from pipeline.train.stage1_config import AblationConfig, ScheduleConfig
from pipeline.train.stage1_strategy import make_strategy
from tests.train import make_scene, one_thread, stage1_cfg  # noqa: F401 (fixture)

pytestmark = pytest.mark.usefixtures("one_thread")

CPU = torch.device("cpu")


def tiny_scene(**kw):
    args = dict(n_views=5, W=20, H=15, eval_idx=(2,), n_points=12)
    args.update(kw)
    return make_scene(**args)


TINY = {"schedule": {"iterations": 12, "feature_start": 6, "log_every": 4, "ckpt_every": 0},
        "appearance": {"sh_degree": 1, "sh_degree_interval": 4, "random_init_points": 40},
        "densify": {"refine_stop_iter": 0, "refine_start_iter": 2, "refine_every": 3, "reset_every": 10_000},
        "field": {"pe_freqs": 3, "width": 16}}


def tiny_cfg(**groups: dict) -> Stage1Config:
    return stage1_cfg(TINY, **groups)


def make_trainer(data, cfg, seed: int = 0) -> Stage1Trainer:
    torch.manual_seed(seed)
    return Stage1Trainer(data.validate(cfg), cfg.checked(), CPU, backend="torch", seed=seed)


# ----- config / data validation -------------------------------------------------------------------------
@pytest.mark.parametrize("group,field,value", [
    ("schedule", "iterations", 0), ("field", "levels", ["s", "x"]), ("field", "levels", []),
    ("appearance", "ssim_lambda", 1.5), ("field", "layers", 1), ("appearance", "init_opacity", 1.0),
    ("appearance", "random_init_depth", [2.0, 1.0]), ("appearance", "random_init_depth", [1.0]),
    ("schedule", "batch_size", 0), ("schedule", "batch_size", 10), ("schedule", "iterations", "many"),
    ("densify", "absgrad", 1), ("field", "visible_only", "sometimes")])
def test_config_errors_name_the_field(group, field, value):
    """From params.yaml (the loader) and built in Python (checked()): the same error, naming the field."""
    with pytest.raises(ParamError, match=rf"^stage1\.{group}\.{field}"):
        stage1_cfg({group: {field: value}})
    default = getattr(Stage1Config(), group)
    direct = Stage1Config(**{group: dataclasses.replace(default, **{field: value})})
    with pytest.raises(ParamError, match=rf"^stage1\.{group}\.{field}"):
        direct.checked()


def test_config_feature_start_beyond_iterations():
    with pytest.raises(ParamError, match=r"stage1\.schedule\.feature_start: must be <= iterations \(10\)"):
        stage1_cfg(schedule={"iterations": 10, "feature_start": 11})
    assert Stage1Config().checked() == Stage1Config()  # the paper defaults are valid


def test_config_keys_that_do_nothing_are_refused():
    """The seed is base.seed (train_stage1's argument): `stage1.seed` would be silently overridden, so it is
    an unknown key, as is a flat key of the old layout."""
    for bad in ({"seed": 3}, {"iterations": 10}, {"schedule": {"seed": 3}}, {"densify": {"densify_until": 5}}):
        with pytest.raises(ParamError, match="unknown parameter"):
            stage1_cfg(bad)


def test_checked_converts_as_the_loader_does():
    cfg = Stage1Config(schedule=ScheduleConfig(iterations=20, feature_start=10),
                       ablation=AblationConfig(contrastive_temperature=1))
    got = cfg.checked()
    assert got.ablation.contrastive_temperature == 1.0 and isinstance(got.ablation.contrastive_temperature, float)
    assert got == stage1_cfg({"schedule": {"iterations": 20, "feature_start": 10},
                              "ablation": {"contrastive_temperature": 1}})


def test_run_key_leaves_out_only_the_cadence_and_the_joint_render():
    a = tiny_cfg()
    key = a.run_key()
    assert "log_every" not in key["schedule"] and "joint_render" not in key["field"]
    assert key["schedule"]["iterations"] == 12 and key["densify"]["refine_every"] == 3
    same = tiny_cfg(schedule={"log_every": 3, "eval_every": 2, "ckpt_every": 5}, field={"joint_render": "fused"})
    assert same.run_key() == key
    assert tiny_cfg(densify={"reset_every": 9}).run_key() != key


def test_strategy_is_the_densify_group():
    """make_strategy hands the whole group over: every densify setting reaches the strategy unchanged."""
    cfg = tiny_cfg(densify={"refine_start_iter": 7, "prune_opa": 0.02, "absgrad": True, "fix_opacity_reset": False})
    st = dataclasses.asdict(make_strategy(cfg.densify))
    assert {k: st[k] for k in dataclasses.asdict(cfg.densify)} == dataclasses.asdict(cfg.densify)
    assert st["verbose"] is False and st["refine_start_iter"] == 7 and st["absgrad"] is True


def test_data_validate_names_the_field():
    data, cfg = tiny_scene(), tiny_cfg()
    with pytest.raises(InputError, match="'ld_index'"):
        dataclasses.replace(data, ld_index=data.ld_index.astype(np.int64)).validate(cfg)
    with pytest.raises(InputError, match="'codes'"):
        dataclasses.replace(data, codes=data.codes[:, :8]).validate(cfg)
    with pytest.raises(InputError, match="'train_idx'"):
        dataclasses.replace(data, train_idx=np.array([0, 99])).validate(cfg)
    bad = data.ld_index.copy()
    bad[0, 0, 0, 0] = len(data.codes)
    with pytest.raises(InputError, match="'ld_index'"):
        dataclasses.replace(data, ld_index=bad).validate(cfg)


# ----- densification ------------------------------------------------------------------------------------
def _assert_in_step(tr: Stage1Trainer) -> None:
    n = tr.n_gaussians
    for k in GAUSSIAN_KEYS:
        assert tr.params[k].shape[0] == n, k
    for k, opt in tr.optimizers.items():
        (p,) = opt.param_groups[0]["params"]
        assert p is tr.params[k], k  # the optimizer optimises the live tensor
        for name, v in opt.state[p].items():
            if name != "step":
                assert v.shape == p.shape, (k, name)
    for k in ("grad2d", "count"):
        v = tr.strategy_state.get(k)
        assert v is None or v.shape[0] == n, k


def test_densification_keeps_every_tensor_in_step():
    data = tiny_scene()
    # grow_grad2d ~ 0: every visible Gaussian is duplicated/split at each refine step (3, 6)
    cfg = tiny_cfg(schedule={"iterations": 8, "feature_start": 4},
                   densify={"refine_stop_iter": 8, "grow_grad2d": 1e-12})
    tr = make_trainer(data, cfg)
    n0 = tr.n_gaussians
    sizes = []
    for step in range(cfg.schedule.iterations):
        tr.train_step(step)
        _assert_in_step(tr)
        sizes.append(tr.n_gaussians)
    assert sizes[-1] > n0 and len(set(sizes)) >= 3  # it grew at several refine steps
    # sem_opacities had Adam moments (joint phase from step 4) when step 6 densified
    st = tr.optimizers["sem_opacities"].state[tr.params["sem_opacities"]]
    assert st["exp_avg"].shape == (tr.n_gaussians,) and st["exp_avg"].abs().sum() > 0


def test_opacity_reset_fires_unlike_gsplat_153():
    densify = {"refine_stop_iter": 5, "reset_every": 4, "refine_start_iter": 100}
    data, cfg = tiny_scene(), tiny_cfg(schedule={"iterations": 5, "feature_start": 5}, densify=densify)
    tr = make_trainer(data, cfg)
    for step in range(5):
        tr.train_step(step)
    assert torch.sigmoid(tr.params["opacities"]).max() <= 2 * cfg.densify.prune_opa + 1e-6
    # the upstream strategy (fix off) leaves them alone
    cfg2 = tiny_cfg(schedule={"iterations": 5, "feature_start": 5}, densify={**densify, "fix_opacity_reset": False})
    tr2 = make_trainer(data, cfg2)
    assert not make_strategy(cfg2.densify).fix_opacity_reset
    for step in range(5):
        tr2.train_step(step)
    assert torch.sigmoid(tr2.params["opacities"]).max() > 2 * cfg.densify.prune_opa


# ----- frozen points ------------------------------------------------------------------------------------
def test_frozen_points_keep_means_and_count():
    data = tiny_scene()
    cfg = tiny_cfg(schedule={"iterations": 10, "feature_start": 4},
                   densify={"refine_stop_iter": 10, "grow_grad2d": 1e-12}, appearance={"frozen_points": True})
    res = train_stage1(data, cfg, CPU, backend="torch")
    g = res.gaussians
    np.testing.assert_array_equal(g["means"], data.points_xyz)  # Gaussian i is still point i
    assert all(len(v) == len(data.points_xyz) for v in g.values())
    assert not np.allclose(g["sem_opacities"], g["sem_opacities"][0])  # the rest did train
    assert all(c["n_gaussians"] == len(data.points_xyz) for c in res.curves)


# ----- divergence ---------------------------------------------------------------------------------------
def test_nan_codes_raise_training_error_naming_l_ld():
    data = tiny_scene()
    data = dataclasses.replace(data, codes=np.full_like(data.codes, np.nan))
    cfg = tiny_cfg(schedule={"iterations": 8, "feature_start": 3})
    with pytest.raises(TrainingError, match=r"l_ld.*iteration 3"):
        train_stage1(data, cfg, CPU, backend="torch")


def test_nan_photometric_raises_training_error_naming_l_pho(monkeypatch):
    real = trainer_mod.photometric_loss
    calls = {"n": 0}

    def poisoned(pred, target, lam):
        calls["n"] += 1
        out = real(pred, target, lam)
        return out * float("nan") if calls["n"] == 3 else out  # the third iteration (step 2)

    monkeypatch.setattr(trainer_mod, "photometric_loss", poisoned)
    with pytest.raises(TrainingError, match=r"l_pho.*iteration 2"):
        train_stage1(tiny_scene(), tiny_cfg(schedule={"iterations": 6}), CPU, backend="torch")


# ----- initialisation without sparse points -------------------------------------------------------------
def test_no_sparse_points_random_init_in_frusta(capsys):
    data = tiny_scene()
    data = dataclasses.replace(data, points_xyz=np.zeros((0, 3), np.float32),
                               points_rgb=np.zeros((0, 3), np.uint8))
    cfg = tiny_cfg(appearance={"random_init_points": 64})
    tr = make_trainer(data, cfg)
    assert "no sparse points" in capsys.readouterr().err
    assert tr.n_gaussians == 64
    xyz = tr.params["means"].detach().numpy().astype(np.float64)
    near, far = (f * tr.scene_scale for f in cfg.appearance.random_init_depth)
    ph = np.concatenate([xyz, np.ones((64, 1))], 1)
    inside = np.zeros(64, bool)
    for v in range(len(data.K)):
        cam = ph @ data.w2c[v].T.astype(np.float64)
        z = cam[:, 2]
        uv = cam[:, :3] @ data.K[v].T.astype(np.float64)
        u, w = uv[:, 0] / z, uv[:, 1] / z
        inside |= (z > near * 0.999) & (z < far * 1.001) & (u > -0.01) & (u < 20.01) & (w > -0.01) & (w < 15.01)
    assert inside.all()
    stats = tr.train_step(0)  # and it trains
    assert torch.isfinite(stats.loss)


# ----- helpers for stage 2 ------------------------------------------------------------------------------
def test_loader_and_render_helpers_are_consistent():
    from pipeline.models.trained import load_stage1_model
    from pipeline.render.scene import gaussian_ld_features, render_features, render_ld

    data = tiny_scene()
    cfg = tiny_cfg(schedule={"iterations": 8, "feature_start": 2})
    res = train_stage1(data, cfg, CPU, backend="torch")
    assert set(res.metrics) >= {"psnr", "ssim", "ld_cos", "ld_cos_s", "ld_cos_m", "ld_cos_l"}
    assert all(np.isfinite(res.metrics[k]) for k in ("psnr", "ssim", "ld_cos"))
    g, f = load_stage1_model(res.gaussians, res.field_state, CPU)
    feats = gaussian_ld_features(g, f)
    assert feats.shape == (len(res.gaussians["means"]), 3, cfg.field.ld_dim)
    Ks, w2c = torch.as_tensor(data.K[:2]), torch.as_tensor(data.w2c[:2])
    with torch.no_grad():
        m = render_ld(g, f, Ks, w2c, 20, 15, level=1, backend="torch")
        ref = render_features(g, feats[:, 1], Ks, w2c, 20, 15, backend="torch")
    assert m.shape == (2, 15, 20, cfg.field.ld_dim)
    torch.testing.assert_close(m, ref)
