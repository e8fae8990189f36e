"""Stage 1 on CUDA with the gsplat backend (run on the device machine: pytest -m gpu -s)."""

from __future__ import annotations

import dataclasses
import time
import warnings

import numpy as np
import pytest
import torch

from pipeline.errors import TrainingError
from pipeline.models.gaussians import random_points_in_frusta
from pipeline.train.stage1 import Stage1Config, Stage1Data, Stage1Trainer, train_stage1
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
    cfg = synth_cfg(12)
    cfg = dataclasses.replace(cfg, feature_start=5, refine_start=100, log_every=4, eval_every=0)
    with pytest.raises(TrainingError, match=r"l_ld.*iteration 5"):  # found at the log step 8, names 5
        train_stage1(data, cfg, CUDA)


def test_gpu_resume_counts_only_new_work(tmp_path):
    data = make_scene(n_views=5, W=20, H=15, eval_idx=(2,), n_points=12)
    cfg = dataclasses.replace(synth_cfg(20), refine_start=4, refine_every=4, ckpt_every=5, eval_every=0)
    a = train_stage1(data, cfg, CUDA, ckpt_dir=tmp_path, stop_at=12)
    b = train_stage1(data, cfg, CUDA, ckpt_dir=tmp_path)
    assert (a.work_done, b.work_done, b.iterations_done) == (12, 8, 20)
    assert all(np.isfinite(v).all() for v in b.gaussians.values())


def _big_scene(n: int, W: int = 988, H: int = 731, seed: int = 0) -> Stage1Data:
    rng = np.random.default_rng(seed)
    K = np.array([[800.0, 0, W / 2], [0, 800.0, H / 2], [0, 0, 1]], np.float32)
    w2c = np.tile(np.eye(4, dtype=np.float32), (2, 1, 1))
    w2c[1, 0, 3] = 0.2
    xyz = random_points_in_frusta(K[None], w2c[:1], W, H, n, 2.0, 6.0, torch.Generator().manual_seed(seed))
    codes = rng.normal(size=(64, 16)).astype(np.float32)
    return Stage1Data(images=rng.integers(0, 256, (2, H, W, 3), dtype=np.uint8), K=np.stack([K, K]), w2c=w2c,
                      train_idx=np.array([0, 1]), eval_idx=np.array([], np.int64), points_xyz=xyz,
                      points_rgb=rng.integers(0, 256, (n, 3), dtype=np.uint8),
                      ld_index=rng.integers(-1, 64, (2, 3, H, W)).astype(np.int32), codes=codes)


def _time_steps(tr: Stage1Trainer, first: int, n: int) -> float:
    for s in range(first, first + 3):  # warm-up
        tr.train_step(s)
    torch.cuda.synchronize()
    t = time.perf_counter()
    for s in range(first + 3, first + 3 + n):
        tr.train_step(s)
    torch.cuda.synchronize()
    return (time.perf_counter() - t) / n * 1e3


@pytest.mark.parametrize("n", [500_000, 1_000_000])
def test_gpu_joint_step_cost(n):
    """Joint (RGB + field + 16-ch semantic render) step vs the appearance-only step, same Gaussians, no
    densification; and no host sync inside the joint steps (outside gsplat's own)."""
    data = _big_scene(n)
    cfg = Stage1Config(iterations=10_000, feature_start=1000, densify_until=0, sh_degree=3, sh_degree_interval=1,
                       log_every=10_000, ckpt_every=0)
    torch.manual_seed(0)
    tr = Stage1Trainer(data, cfg.validate(), CUDA)
    torch.cuda.reset_peak_memory_stats()
    plain = _time_steps(tr, 3, 20)
    mem_plain = torch.cuda.max_memory_allocated() / 2**30
    tr.train_step(1000)  # sets the field's box
    joint = _time_steps(tr, 1001, 20)
    mem_joint = torch.cuda.max_memory_allocated() / 2**30
    fp32 = dataclasses.replace(cfg, field_bf16=False)
    tr.cfg = fp32
    joint32 = _time_steps(tr, 1030, 20)
    tr.cfg = cfg
    torch.cuda.set_sync_debug_mode("warn")
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        for s in range(1060, 1063):
            tr.train_step(s)
    torch.cuda.set_sync_debug_mode(0)
    syncs = sorted({str(x.message).splitlines()[0][:100] for x in w})
    print(f"\n[stage1 bench] N={n} 988x731: plain {plain:.2f} ms ({mem_plain:.2f} GB), joint bf16 {joint:.2f} ms "
          f"({joint / plain:.2f}x, {mem_joint:.2f} GB), joint fp32 {joint32:.2f} ms ({joint32 / plain:.2f}x); "
          f"sync warnings in 3 joint steps: {len(w)} {syncs}")
    assert joint / plain < 4.5  # the naive design measured 4.5-4.8x (reference/gpu_floors.md)
