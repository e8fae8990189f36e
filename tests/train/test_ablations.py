"""The stage-1 ablation switches (paper §4): each changes the computation, and the defaults change nothing.

(The stage-2 switches are tested in test_stage2.py: random vs k-means codebook init, MLP vs attention.)
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from pipeline.models.field import GaussianFeatureField, PerGaussianFeatures
from pipeline.models.trained import load_stage1_model
from pipeline.render import rasterize
from pipeline.render.scene import gaussian_ld_features, render_features, render_ld
from pipeline.train.losses import mask_contrastive_loss, mask_contrastive_loss_reference
from pipeline.train.stage1 import train_stage1
from tests.train import one_thread, stage1_cfg  # noqa: F401 (fixture)
from tests.train.test_stage1 import CPU, make_trainer, tiny_cfg, tiny_scene

pytestmark = pytest.mark.usefixtures("one_thread")


def _arrays(res) -> dict[str, np.ndarray]:
    return {**{f"g.{k}": v for k, v in res.gaussians.items()}, **{f"f.{k}": v for k, v in res.field_state.items()}}


def _assert_same(a, b) -> None:
    x, y = _arrays(a), _arrays(b)
    assert x.keys() == y.keys()
    for k in x:
        np.testing.assert_array_equal(x[k], y[k], err_msg=k)


def _differs(a, b) -> bool:
    x, y = _arrays(a), _arrays(b)
    return x.keys() != y.keys() or any(not np.array_equal(x[k], y[k]) for k in x)


# densification on (grow_grad2d tiny) so every per-Gaussian tensor goes through duplicate/split/prune
CFG = {"schedule": {"iterations": 10, "feature_start": 4}, "densify": {"refine_stop_iter": 10, "grow_grad2d": 1e-6}}


def _cfg(**ablation):
    """CFG on the tiny test config, with these ablation settings."""
    return tiny_cfg(**CFG, ablation=ablation)


def test_defaults_are_the_full_method_bitwise():
    data = tiny_scene()
    default = train_stage1(data, _cfg(), CPU, backend="torch")
    explicit = train_stage1(data, _cfg(ld_supervision="ld", feature_source="field", semantic_opacity=True), CPU,
                            backend="torch")
    _assert_same(default, explicit)
    assert "ld_features" not in default.gaussians and default.field_state
    assert not np.array_equal(default.gaussians["sem_opacities"], default.gaussians["opacities"])


@pytest.mark.parametrize("field,value", [("ld_supervision", "clip"), ("feature_source", "mlp"),
                                         ("semantic_opacity", 1), ("contrastive_temperature", 0.0),
                                         ("contrastive_pixels", 0), ("ld_features_lr", -1.0)])
def test_switch_validation_names_the_field(field, value):
    from pipeline.core.errors import ParamError

    with pytest.raises(ParamError, match=rf"^stage1\.ablation\.{field}"):
        stage1_cfg({"ablation": {field: value}})


# ----- w/o Gaussian Feature Field ----------------------------------------------------------------------
def test_per_gaussian_features_replace_the_field(tmp_path):
    from pipeline.core.schemas import STAGE1
    from pipeline.core.store import StoreWriter
    from pipeline.models.trained import load_stage1

    data = tiny_scene()
    cfg = _cfg(feature_source="per_gaussian")
    tr = make_trainer(data, cfg)
    assert isinstance(tr.field, PerGaussianFeatures) and not list(tr.field.parameters())
    assert "ld_features" in tr.optimizers and tr.field_optimizer is None
    init = tr.params["ld_features"].detach().clone()
    res = train_stage1(data, cfg, CPU, backend="torch")
    g = res.gaussians
    n = len(g["means"])
    assert n > len(init)  # densified, and ld_features kept in step
    assert g["ld_features"].shape == (n, len(cfg.field.levels), cfg.field.ld_dim)
    assert res.field_state == {}  # no field weights
    assert not np.allclose(g["ld_features"][:len(init)], init.numpy())  # they trained
    assert np.isfinite(res.metrics["ld_cos"])
    # stored form: an ld_features array and no field.* arrays; the loader dispatches on it
    with StoreWriter(tmp_path / "stage1.zarr", STAGE1, stage="stage1", params={},
                     attrs={"scene": "t", "levels": list(cfg.field.levels), "scene_scale": res.scene_scale}) as w:
        for k, a in g.items():
            w.write(k, a)
    model = load_stage1(tmp_path / "stage1.zarr", CPU)
    assert isinstance(model.field, PerGaussianFeatures)
    feats = gaussian_ld_features(model.gaussians, model.field)  # [N, L, d]
    np.testing.assert_array_equal(feats.numpy(), g["ld_features"])
    Ks, w2c = torch.as_tensor(data.K[:2]), torch.as_tensor(data.w2c[:2])
    with torch.no_grad():
        m = render_ld(model.gaussians, model.field, Ks, w2c, 20, 15, level=1, backend="torch")
        ref = render_features(model.gaussians, feats[:, 1], Ks, w2c, 20, 15, backend="torch")
    torch.testing.assert_close(m, ref, rtol=0, atol=0)


def test_loader_rejects_both_feature_sources():
    from pipeline.core.errors import InputError

    data = tiny_scene()
    res = train_stage1(data, tiny_cfg(schedule={"iterations": 5, "feature_start": 3},
                                      ablation={"feature_source": "per_gaussian"}), CPU, backend="torch")
    field = GaussianFeatureField(3, 16, 3, 3, 16).state_arrays()
    with pytest.raises(InputError, match="ld_features"):
        load_stage1_model(res.gaussians, field, CPU)


# ----- w/o LD supervision (contrastive) ----------------------------------------------------------------
def test_contrastive_loss_matches_reference_and_orders():
    g = torch.Generator().manual_seed(0)
    feats = torch.randn(24, 5, generator=g, dtype=torch.float64)
    ids = torch.randint(0, 4, (24,), generator=g)
    valid = torch.rand(24, generator=g) > 0.2
    fast = mask_contrastive_loss(feats, ids, valid, 0.1)
    torch.testing.assert_close(fast, mask_contrastive_loss_reference(feats, ids, valid, 0.1))
    # features that separate the masks score lower than random ones
    onehot = torch.nn.functional.one_hot(ids, 5).double()
    assert mask_contrastive_loss(onehot, ids, valid, 0.1) < fast
    # no positive pair anywhere: 0, finite gradient
    f = feats.clone().requires_grad_(True)
    out = mask_contrastive_loss(f, torch.arange(24), valid, 0.1)
    out.backward()
    assert out.item() == 0.0 and torch.isfinite(f.grad).all()


def test_contrastive_never_reads_the_codes():
    data = tiny_scene()
    fake = dataclasses.replace(data, codes=np.random.default_rng(5).normal(size=data.codes.shape).astype(np.float32))
    cfg = _cfg(ld_supervision="contrastive", contrastive_pixels=256)
    a = train_stage1(data, cfg, CPU, backend="torch")
    b = train_stage1(fake, cfg, CPU, backend="torch")
    _assert_same(a, b)  # the codes play no part
    ld = _cfg(ld_supervision="ld", contrastive_pixels=256)
    assert _differs(train_stage1(data, ld, CPU, backend="torch"), train_stage1(fake, ld, CPU, backend="torch"))
    assert _differs(a, train_stage1(data, ld, CPU, backend="torch"))  # and it is a different loss
    joint = [c for c in a.curves if c["step"] > cfg.schedule.feature_start]
    assert joint and all(np.isfinite(c["l_ld"]) and c["l_ld"] > 0 for c in joint)


# ----- w/o semantic opacity ----------------------------------------------------------------------------
def test_without_semantic_opacity_renders_with_appearance_opacity():
    data = tiny_scene()
    cfg = _cfg(semantic_opacity=False)
    start = cfg.schedule.feature_start
    tr = make_trainer(data, cfg)
    for step in range(start):
        tr.train_step(step)
    cams = tr.schedule[start]
    tr.field.set_bounds(tr.params["means"])
    with torch.no_grad():
        got = tr.render_ld(cams, 1)
        p = tr.params
        m = tr.field(p["means"], p["sh0"], 1)
        ref, _, _ = rasterize(p["means"], p["quats"], torch.exp(p["scales"]), torch.sigmoid(p["opacities"]), m,
                              tr.w2c[cams], tr.Ks[cams], tr.W, tr.H, backgrounds=m.new_zeros(len(cams), m.shape[1]),
                              backend="torch")
    torch.testing.assert_close(got, ref, rtol=0, atol=0)
    sem0 = tr.params["sem_opacities"].detach().clone()
    tr.train_step(start)  # a joint step
    assert "sem_opacities" not in tr.optimizers and tr.params["sem_opacities"].grad is None
    assert tr.params["opacities"].requires_grad
    if len(sem0) == tr.n_gaussians:
        torch.testing.assert_close(tr.params["sem_opacities"].detach(), sem0)
    res = train_stage1(data, cfg, CPU, backend="torch")
    np.testing.assert_array_equal(res.gaussians["sem_opacities"], res.gaussians["opacities"])  # stored form
    # the full method does learn alpha^s (so this test can fail)
    full = make_trainer(data, _cfg())
    for step in range(start + 1):
        full.train_step(step)
    assert "sem_opacities" in full.optimizers
    assert full.optimizers["sem_opacities"].state[full.params["sem_opacities"]]["exp_avg"].abs().sum() > 0



def test_all_switches_resume_bitwise(tmp_path):
    """Interrupted at 9 of 15 (inside densification and the joint phase) and resumed == uninterrupted, with
    every stage-1 switch on (per-Gaussian Adam moments, frozen alpha^s, the per-step contrastive sampler)."""
    from tests.train.test_stage1_resume import assert_same, cfg, scene

    data = scene()
    c = cfg(ablation={"ld_supervision": "contrastive", "feature_source": "per_gaussian", "semantic_opacity": False,
                      "contrastive_pixels": 128})
    whole = train_stage1(data, c, CPU, backend="torch")
    train_stage1(data, c, CPU, tmp_path, backend="torch", stop_at=9)
    resumed = train_stage1(data, c, CPU, tmp_path, backend="torch")
    assert resumed.work_done == 6
    assert_same(whole, resumed)
    assert "ld_features" in resumed.gaussians

# ----- CUDA / gsplat (device machine: pytest -m gpu -s tests/train/test_ablations.py) -----------------------
@pytest.mark.gpu
@pytest.mark.parametrize("switch", [{}, {"ld_supervision": "contrastive"}, {"feature_source": "per_gaussian"},
                                    {"semantic_opacity": False}])
def test_gpu_each_switch_trains(switch):
    from tests.train import make_scene
    from tests.train.test_stage1_synthetic import synth_cfg

    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    data = make_scene()
    cfg = synth_cfg(300, ablation=switch)
    res = train_stage1(data, cfg, torch.device("cuda"))  # backend auto -> gsplat
    m = res.metrics
    print("gpu ablation", switch or "full", {k: round(v, 4) for k, v in m.items()})
    assert m["psnr"] > 22.0 and np.isfinite(m["ld_cos"])
    n = len(res.gaussians["means"])
    assert n > len(data.points_xyz) and all(len(a) == n for a in res.gaussians.values())
    assert ("ld_features" in res.gaussians) == (cfg.ablation.feature_source == "per_gaussian")
    if cfg.ablation.ld_supervision == "ld":
        assert m["ld_cos"] > 0.6
