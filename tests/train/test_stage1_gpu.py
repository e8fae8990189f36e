"""Stage 1 on CUDA with the gsplat backend (run on the device machine: pytest -m gpu -s)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from pipeline.core.errors import TrainingError
from pipeline.train.stage1 import train_stage1
from tests.train import make_scene
from tests.train.test_stage1_synthetic import synth_cfg

pytestmark = pytest.mark.gpu
CUDA = torch.device("cuda")


def test_gpu_synthetic_scene_trains_to_threshold():
    res = train_stage1(make_scene(), synth_cfg(300), CUDA)  # backend auto -> gsplat
    m = res.metrics
    print("gpu synthetic metrics", {k: round(v, 4) for k, v in m.items()})
    assert m["psnr"] > 24.0 and m["ssim"] > 0.8 and m["ld_cos"] > 0.8


def test_gpu_nan_is_reported_with_its_first_iteration():
    data = make_scene(n_views=5, W=20, H=15, eval_idx=(2,), n_points=12)
    data = dataclasses.replace(data, codes=np.full_like(data.codes, np.nan))
    cfg = synth_cfg(12, schedule={"feature_start": 5, "log_every": 4, "eval_every": 0},
                    densify={"refine_start_iter": 100})
    with pytest.raises(TrainingError, match=r"l_ld.*iteration 5"):  # found at the log step 8, names 5
        train_stage1(data, cfg, CUDA)


def test_gpu_resume_counts_only_new_work(tmp_path):
    data = make_scene(n_views=5, W=20, H=15, eval_idx=(2,), n_points=12)
    cfg = synth_cfg(20, schedule={"ckpt_every": 5, "eval_every": 0},
                    densify={"refine_start_iter": 4, "refine_every": 4})
    a = train_stage1(data, cfg, CUDA, ckpt_dir=tmp_path, stop_at=12)
    b = train_stage1(data, cfg, CUDA, ckpt_dir=tmp_path)
    assert (a.work_done, b.work_done, b.iterations_done) == (12, 8, 20)
    assert all(np.isfinite(v).all() for v in b.gaussians.values())
