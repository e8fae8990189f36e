"""Stage 1 of OpenGaFF: 3DGS appearance, then jointly the Gaussian Feature Field with its semantic opacity.

`train_stage1` runs the loop (Stage1Trainer does one iteration), logs curves, evaluates, and checkpoints into
`ckpt_dir` so an interrupted run resumes where it stopped. A checkpoint is resumed only if its key (schema,
every setting but the logging cadence, and a fingerprint of the input arrays) matches; otherwise training
starts over and the stale file is replaced at the first checkpoint (pipeline.train.checkpoint). All randomness
is seeded from `seed` (base.seed in the pipeline; global torch RNG inside a fork, so the caller's RNG is untouched; its state is saved in the checkpoint), so
on CPU the same inputs give bit-identical arrays, resumed or not.
"""

from __future__ import annotations

from pathlib import Path

import torch

from pipeline.core.progress import Progress, log
from pipeline.models.gaussians import gaussians_to_numpy
from pipeline.train.checkpoint import load_checkpoint, save_checkpoint
from pipeline.train.stage1_config import Stage1Config, Stage1Data, Stage1Result, run_key_hash
from pipeline.train.stage1_eval import evaluate_views
from pipeline.train.stage1_trainer import Stage1Trainer, StepStats

__all__ = ["Stage1Config", "Stage1Data", "Stage1Result", "Stage1Trainer", "train_stage1", "CKPT_NAME"]

CKPT_NAME = "stage1_ckpt.pt"


def _rng_state(device: torch.device) -> dict:
    st = {"cpu": torch.get_rng_state()}
    if device.type == "cuda":
        st["cuda"] = torch.cuda.get_rng_state(device)
    return st


def _set_rng_state(st: dict, device: torch.device) -> None:
    torch.set_rng_state(st["cpu"])
    if device.type == "cuda" and "cuda" in st:
        torch.cuda.set_rng_state(st["cuda"], device)


def _curve_point(step: int, s: StepStats, n: int) -> dict[str, float]:
    nan = float("nan")
    return {"step": float(step), "loss": s.loss.item(), "l_pho": s.l_pho.item(),
            "l_ld": nan if s.l_ld is None else s.l_ld.item(), "psnr": s.psnr.item(),
            "ld_cos": nan if s.ld_cos is None else s.ld_cos.item(), "n_gaussians": float(n)}


def _evaluate(tr: Stage1Trainer) -> dict[str, float]:
    views = tr.eval_idx
    if len(views) == 0:
        return {}
    cfg = tr.cfg
    m = evaluate_views(tr.params, tr.field, tr.images, tr.Ks, tr.w2c, tr.ld_index, tr.codes, views,
                       cfg.field.levels, near_plane=cfg.appearance.near_plane, far_plane=cfg.appearance.far_plane,
                       backend=tr.backend, bf16=cfg.field.bf16, semantic_opacity=cfg.ablation.semantic_opacity)
    m["n_gaussians"] = float(tr.n_gaussians)
    return m


@torch.no_grad()
def semantic_support(tr: Stage1Trainer) -> torch.Tensor:
    """float32 [N]: each Gaussian's semantic blending weight summed over the masked pixels of the training views
    (pipeline.render.weights.blend_votes with the opacity L_LD renders with). 0 = no supervision ever reached it:
    its m_i is whatever the field extrapolates there, so queries must not select it."""
    from pipeline.render.weights import blend_votes

    opa = torch.sigmoid(tr.params["sem_opacities"] if tr.cfg.ablation.semantic_opacity else tr.params["opacities"])
    views = tr.train_idx.tolist()
    maps = [torch.where(tr.covered[v], 0, -1) for v in views]  # [H, W] class 0 where some mask covers the pixel
    return blend_votes(tr.params, opa, tr.Ks[views], tr.w2c[views], maps, 1, tr.W, tr.H)[:, 0]


def train_stage1(data: Stage1Data, cfg: Stage1Config, device: torch.device, ckpt_dir: Path | None = None,
                 backend: str = "auto", *, seed: int = 0, stop_at: int | None = None) -> Stage1Result:
    """Train (or resume) stage 1 and return the arrays, curves and eval metrics.

    stop_at: stop after this many completed iterations (checkpointing there), as if interrupted -- used by
    resume tests and for time-sliced runs; the returned result is then that of the partial model.
    """
    cfg = cfg.checked()
    data.validate(cfg)
    device = torch.device(device)
    sched = cfg.schedule
    ckpt_path = Path(ckpt_dir) / CKPT_NAME if ckpt_dir is not None else None
    key = run_key_hash(cfg, data, seed) if ckpt_path is not None else ""
    end = sched.iterations if stop_at is None else max(0, min(int(stop_at), sched.iterations))
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(seed)
        tr = Stage1Trainer(data, cfg, device, backend, seed=seed)
        start, curves, eval_curves = 0, [], []
        ck = load_checkpoint(ckpt_path, key, "stage1:") if ckpt_path is not None else None
        if ck is not None:
            tr.load_state_dict(ck["trainer"])
            _set_rng_state(ck["rng"], device)
            start, curves, eval_curves = int(ck["step"]), list(ck["curves"]), list(ck["eval_curves"])
            log(f"stage1: resuming from {ckpt_path} at iteration {start}/{sched.iterations}")

        def save(step: int) -> None:
            tr.raise_if_diverged()  # never checkpoint a diverged state
            save_checkpoint(ckpt_path, key, {"step": step, "trainer": tr.state_dict(), "rng": _rng_state(device),
                                             "curves": curves, "eval_curves": eval_curves}, "stage-1 checkpoint")

        with Progress(sched.iterations, "stage1") as prog:
            prog.n = start
            for step in range(start, end):
                stats = tr.train_step(step)
                done = step + 1
                if done % sched.log_every == 0 or done == sched.iterations:
                    tr.raise_if_diverged()
                    curves.append(_curve_point(done, stats, tr.n_gaussians))
                    c = curves[-1]
                    prog.fields.update(loss=c["loss"], psnr=c["psnr"], n=tr.n_gaussians)
                if sched.eval_every and done % sched.eval_every == 0 and done != sched.iterations:
                    eval_curves.append({"step": float(done), **_evaluate(tr)})
                if ckpt_path is not None and sched.ckpt_every and done % sched.ckpt_every == 0 and done != end:
                    save(done)
                prog.update(1)
        tr.raise_if_diverged()
        if ckpt_path is not None and end > start:
            save(end)
        metrics = _evaluate(tr)
        support = semantic_support(tr).cpu().numpy().astype("float32")
    gaussians = gaussians_to_numpy(tr.params)
    if not cfg.ablation.semantic_opacity:  # "w/o semantic opacity": the stored model renders LD with the appearance opacity
        gaussians["sem_opacities"] = gaussians["opacities"].copy()
    return Stage1Result(
        gaussians=gaussians, field_state=tr.field.state_arrays(), curves=curves,
        eval_curves=eval_curves, metrics=metrics, work_done=max(0, end - start),
        iterations_done=max(start, end), scene_scale=tr.scene_scale, levels=tuple(cfg.field.levels), sem_support=support,
    )  # fmt: skip
