"""Stage 1 learns a small synthetic scene: 4 coloured spheres, 10 cameras (8 train, 2 held out), 40x30 px.

Measured on the 2-core dev box (one torch thread, torch backend), 300 iterations in 5-8 s, seeds 0/1/2:
held-out PSNR 25.5 / 26.3 / 26.1 dB, SSIM 0.886 / 0.897 / 0.894, LD cosine (mean of s/m/l) 0.917 / 0.909 /
0.919; an untrained model (1 iteration) scores PSNR 20.4 dB (the black background), SSIM 0.42, LD cos 0.12.
The thresholds below leave ~1.5 dB / 0.08 of margin.
"""

from __future__ import annotations

import pytest
import torch

from pipeline.train.stage1 import Stage1Config, train_stage1
from tests.train import make_scene, one_thread, stage1_cfg  # noqa: F401 (fixture)

pytestmark = pytest.mark.usefixtures("one_thread")


def synth_cfg(iterations: int, **groups: dict) -> Stage1Config:
    return stage1_cfg({
        "schedule": {"iterations": iterations, "feature_start": iterations // 2, "log_every": 30, "eval_every": 100,
                     "ckpt_every": 0},
        "densify": {"refine_stop_iter": iterations // 2, "refine_start_iter": 50, "refine_every": 25,
                    "reset_every": 10_000},
        "appearance": {"sh_degree": 1, "sh_degree_interval": 100}, "field": {"pe_freqs": 6, "width": 64}}, **groups)


def test_synthetic_scene_trains_to_threshold():
    data = make_scene()
    base = train_stage1(data, synth_cfg(1), torch.device("cpu"), backend="torch").metrics
    res = train_stage1(data, synth_cfg(300), torch.device("cpu"), backend="torch")
    m = res.metrics
    assert m["psnr"] > 24.0 and m["psnr"] > base["psnr"] + 3.5
    assert m["ssim"] > 0.8
    assert m["ld_cos"] > 0.8 and min(m["ld_cos_s"], m["ld_cos_m"], m["ld_cos_l"]) > 0.75
    assert m["n_gaussians"] > len(data.points_xyz)  # densification grew the model
    assert [e["step"] for e in res.eval_curves] == [100.0, 200.0]
    # the LD loss falls during the joint phase
    ld = [c["l_ld"] for c in res.curves if c["step"] > 150]
    assert ld[-1] < ld[0]
