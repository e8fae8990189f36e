"""Stage 1 with joint_render = "fused" (one fused RGB + LD pass per joint step) follows the two-pass trajectory.

CPU only: the fused kernels run in Triton's interpreter here (slow), so the scene is tiny and the joint phase short.
"""

from __future__ import annotations

import pytest
import torch

from pipeline.core.errors import ParamError
from pipeline.render.fused import INTERPRET
from tests.train import make_scene, one_thread  # noqa: F401 (fixture)
from tests.train.test_stage1 import make_trainer, tiny_cfg

pytestmark = [pytest.mark.usefixtures("one_thread"),
              pytest.mark.skipif(not INTERPRET, reason="CPU tensors need Triton's interpreter (no CUDA here)")]


def _run(joint_render: str, semantic_opacity: bool):
    data = make_scene(n_views=5, W=20, H=15, eval_idx=(2,), n_points=12)
    cfg = tiny_cfg(schedule={"iterations": 8, "feature_start": 4}, field={"joint_render": joint_render},
                   ablation={"semantic_opacity": semantic_opacity})
    tr = make_trainer(data, cfg)
    stats = [tr.train_step(s) for s in range(cfg.schedule.iterations)]
    return stats, {k: v.detach().clone() for k, v in tr.params.items()}


@pytest.mark.parametrize("semantic_opacity", [True, False])
def test_fused_joint_steps_follow_two_passes(semantic_opacity: bool) -> None:
    s2, p2 = _run("two_pass", semantic_opacity=semantic_opacity)
    sf, pf = _run("fused", semantic_opacity=semantic_opacity)
    for a, b in zip(sf, s2):
        torch.testing.assert_close(a.loss, b.loss, rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(a.l_pho, b.l_pho, rtol=1e-4, atol=1e-6)
        if b.l_ld is not None:
            torch.testing.assert_close(a.l_ld, b.l_ld, rtol=1e-4, atol=1e-6)
    assert sf[-1].l_ld is not None and sf[3].l_ld is None  # 4 appearance steps, then 4 joint ones
    for k in p2:
        torch.testing.assert_close(pf[k], p2[k], rtol=1e-3, atol=1e-4, msg=k)
    assert float((pf["sem_opacities"] - p2["sem_opacities"]).abs().max()) < 1e-4


def test_joint_render_is_validated() -> None:
    with pytest.raises(ParamError, match=r"stage1\.field\.joint_render"):
        tiny_cfg(field={"joint_render": "three_pass"})


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available() or INTERPRET, reason="needs CUDA (run on the device machine)")
def test_fused_joint_steps_follow_two_gsplat_passes_on_cuda() -> None:
    """The same on a GPU: compiled fused kernels vs two gsplat calls (fast-math rounding: looser bounds)."""
    from pipeline.train.stage1 import Stage1Trainer

    runs = {}
    for jr in ("two_pass", "fused"):
        data = make_scene(n_views=5, W=40, H=30, eval_idx=(2,), n_points=12)
        cfg = tiny_cfg(schedule={"iterations": 10, "feature_start": 4}, field={"joint_render": jr},
                       appearance={"random_init_points": 400})
        torch.manual_seed(0)
        tr = Stage1Trainer(data.validate(cfg), cfg, torch.device("cuda"), backend="gsplat")
        runs[jr] = [tr.train_step(s) for s in range(cfg.schedule.iterations)]
    for a, b in zip(runs["fused"], runs["two_pass"]):
        print(f"loss {float(a.loss):.6f} vs {float(b.loss):.6f}")
        torch.testing.assert_close(a.loss, b.loss, rtol=1e-3, atol=1e-5)
