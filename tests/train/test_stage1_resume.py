"""Determinism and checkpoint/resume of stage 1 on CPU: results must be *bitwise* equal."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from pipeline.train.stage1 import CKPT_NAME, Stage1Config, train_stage1
from tests.train import make_scene, one_thread, stage1_cfg  # noqa: F401 (fixture)

pytestmark = pytest.mark.usefixtures("one_thread")

CPU = torch.device("cpu")


def scene():
    return make_scene(n_views=5, W=20, H=15, eval_idx=(2,), n_points=12)


# the resume point (9 of 15, 60 %) lies inside densification (refines at 3, 6, 9; until 11) and inside the
# joint phase (from 6), with two views per batch
RESUME = {"schedule": {"iterations": 15, "feature_start": 6, "log_every": 3, "ckpt_every": 4, "batch_size": 2},
          "densify": {"refine_stop_iter": 11, "refine_start_iter": 2, "refine_every": 3, "grow_grad2d": 5e-3,
                      "reset_every": 10},
          "appearance": {"sh_degree": 1, "sh_degree_interval": 5}, "field": {"pe_freqs": 3, "width": 16}}


def cfg(**groups: dict) -> Stage1Config:
    return stage1_cfg(RESUME, **groups)


def assert_same(a, b):
    for k in a.gaussians:
        np.testing.assert_array_equal(a.gaussians[k], b.gaussians[k], err_msg=k)
    assert a.field_state.keys() == b.field_state.keys()
    for k in a.field_state:
        np.testing.assert_array_equal(a.field_state[k], b.field_state[k], err_msg=k)


def test_same_seed_identical_other_seed_differs():
    data = scene()
    a = train_stage1(data, cfg(), CPU, backend="torch")
    b = train_stage1(data, cfg(), CPU, backend="torch")
    assert_same(a, b)
    np.testing.assert_equal(a.curves, b.curves)
    c = train_stage1(data, cfg(), CPU, backend="torch", seed=1)
    assert not np.array_equal(a.gaussians["scales"], c.gaussians["scales"]) or \
        len(a.gaussians["scales"]) != len(c.gaussians["scales"])


def test_resume_continues_bitwise(tmp_path, capsys):
    data = scene()
    full = train_stage1(data, cfg(), CPU, backend="torch")
    assert full.work_done == 15 and full.iterations_done == 15
    part = train_stage1(data, cfg(), CPU, ckpt_dir=tmp_path, backend="torch", stop_at=9)  # 60 %
    assert part.work_done == 9 and (tmp_path / CKPT_NAME).exists()
    assert not list(tmp_path.glob("*.tmp"))
    # a different checkpoint cadence is still the same run
    rest = train_stage1(data, cfg(schedule={"ckpt_every": 5, "eval_every": 0}), CPU, ckpt_dir=tmp_path,
                        backend="torch")
    assert "resuming" in capsys.readouterr().err
    assert rest.work_done == 6 and rest.iterations_done == 15
    assert len({c["n_gaussians"] for c in full.curves}) > 1  # densification did change N across the resume
    assert_same(full, rest)
    np.testing.assert_equal(full.curves, rest.curves)
    assert full.metrics == rest.metrics
    # a finished run resumes to a no-op
    again = train_stage1(data, cfg(), CPU, ckpt_dir=tmp_path, backend="torch")
    assert again.work_done == 0
    assert_same(full, again)


def test_checkpoint_of_other_settings_or_data_is_not_resumed(tmp_path, capsys):
    data = scene()
    short = {"iterations": 10, "feature_start": 5}
    train_stage1(data, cfg(schedule=short), CPU, ckpt_dir=tmp_path, backend="torch", stop_at=6)
    r = train_stage1(data, cfg(schedule=short, field={"lambda_ld": 0.1}), CPU, ckpt_dir=tmp_path,
                     backend="torch", stop_at=2)
    assert "other settings or data; starting fresh" in capsys.readouterr().err and r.work_done == 2
    other = dataclasses.replace(data, images=np.ascontiguousarray(data.images[..., ::-1]))
    r = train_stage1(other, cfg(schedule=short, field={"lambda_ld": 0.1}), CPU, ckpt_dir=tmp_path,
                     backend="torch", stop_at=6)
    assert r.work_done == 6 and "other settings or data" in capsys.readouterr().err
    # nor one of another seed
    r = train_stage1(other, cfg(schedule=short, field={"lambda_ld": 0.1}), CPU, ckpt_dir=tmp_path,
                     backend="torch", seed=1)
    assert r.work_done == 10 and "other settings or data" in capsys.readouterr().err
    # the checkpoint loads with weights_only=True (no pickled objects)
    ck = torch.load(tmp_path / CKPT_NAME, map_location="cpu", weights_only=True)
    assert ck["step"] == 10
