"""Stage 1 of OpenGaFF: 3DGS appearance, then jointly the Gaussian Feature Field with its semantic opacity.

`train_stage1` runs the loop (Stage1Trainer does one iteration), logs curves, evaluates, and checkpoints into
`ckpt_dir` so an interrupted run resumes where it stopped. A checkpoint is resumed only if its key (schema,
every setting but the logging cadence, and a fingerprint of the input arrays) matches; otherwise training
starts over and the stale file is replaced at the first checkpoint. All randomness is seeded from cfg.seed
(global torch RNG inside a fork, so the caller's RNG is untouched; its state is saved in the checkpoint), so
on CPU the same inputs give bit-identical arrays, resumed or not.
"""

from __future__ import annotations

from pathlib import Path

import torch

from pipeline.core.atomic import save_torch_atomic
from pipeline.core.progress import Progress, log
from pipeline.models.gaussians import gaussians_to_numpy
from pipeline.train.stage1_config import Stage1Config, Stage1Data, Stage1Result, run_key_hash
from pipeline.train.stage1_eval import evaluate_views
from pipeline.train.stage1_trainer import Stage1Trainer, StepStats

__all__ = ["Stage1Config", "Stage1Data", "Stage1Result", "Stage1Trainer", "train_stage1", "CKPT_NAME"]

CKPT_NAME = "stage1_ckpt.pt"


def _save_checkpoint(path: Path, payload: dict) -> None:
    """A crash-safe checkpoint (pipeline.core.atomic: temp sibling, then rename); a full disk is one error naming it."""
    save_torch_atomic(payload, path, "stage-1 checkpoint")


def _load_checkpoint(path: Path) -> dict | None:
    """The checkpoint, or None (reported) when it is truncated or foreign: training then starts afresh and the
    file is replaced at the first checkpoint, so a broken file never blocks a rerun."""
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(ck, dict):
            raise TypeError(f"a {type(ck).__name__}, not a checkpoint dict")
        return ck
    except Exception as e:
        log(f"stage1: {path}: unreadable checkpoint ({type(e).__name__}: {str(e).splitlines()[0][:120] if str(e) else ''}); "
            "training from scratch")
        return None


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
    m = evaluate_views(tr.params, tr.field, tr.images, tr.Ks, tr.w2c, tr.ld_index, tr.codes, views,
                       tr.cfg.levels, near_plane=tr.cfg.near_plane, far_plane=tr.cfg.far_plane,
                       backend=tr.backend, bf16=tr.cfg.field_bf16, semantic_opacity=tr.cfg.semantic_opacity)
    m["n_gaussians"] = float(tr.n_gaussians)
    return m


@torch.no_grad()
def semantic_support(tr: Stage1Trainer) -> torch.Tensor:
    """float32 [N]: each Gaussian's semantic blending weight summed over the masked pixels of the training views
    (pipeline.render.weights.blend_votes with the opacity L_LD renders with). 0 = no supervision ever reached it:
    its m_i is whatever the field extrapolates there, so queries must not select it."""
    from pipeline.render.weights import blend_votes

    opa = torch.sigmoid(tr.params["sem_opacities"] if tr.cfg.semantic_opacity else tr.params["opacities"])
    views = tr.train_idx.tolist()
    maps = [torch.where(tr.covered[v], 0, -1) for v in views]  # [H, W] class 0 where some mask covers the pixel
    return blend_votes(tr.params, opa, tr.Ks[views], tr.w2c[views], maps, 1, tr.W, tr.H)[:, 0]


def train_stage1(data: Stage1Data, cfg: Stage1Config, device: torch.device, ckpt_dir: Path | None = None,
                 backend: str = "auto", *, stop_at: int | None = None) -> Stage1Result:
    """Train (or resume) stage 1 and return the arrays, curves and eval metrics.

    stop_at: stop after this many completed iterations (checkpointing there), as if interrupted -- used by
    resume tests and for time-sliced runs; the returned result is then that of the partial model.
    """
    cfg.validate()
    data.validate(cfg)
    device = torch.device(device)
    ckpt_path = Path(ckpt_dir) / CKPT_NAME if ckpt_dir is not None else None
    key = run_key_hash(cfg, data) if ckpt_path is not None else ""
    end = cfg.iterations if stop_at is None else max(0, min(int(stop_at), cfg.iterations))
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(cfg.seed)
        tr = Stage1Trainer(data, cfg, device, backend)
        start, curves, eval_curves = 0, [], []
        if ckpt_path is not None and ckpt_path.exists():
            ck = _load_checkpoint(ckpt_path)
            if ck is None:
                pass
            elif ck.get("key") == key:
                tr.load_state_dict(ck["trainer"])
                _set_rng_state(ck["rng"], device)
                start, curves, eval_curves = int(ck["step"]), list(ck["curves"]), list(ck["eval_curves"])
                log(f"stage1: resuming from {ckpt_path} at iteration {start}/{cfg.iterations}")
            else:
                log(f"stage1: {ckpt_path} was made with other settings or data; training from scratch")

        def save(step: int) -> None:
            tr.raise_if_diverged()  # never checkpoint a diverged state
            _save_checkpoint(ckpt_path, {"key": key, "step": step, "trainer": tr.state_dict(),
                                         "rng": _rng_state(device), "curves": curves,
                                         "eval_curves": eval_curves})

        with Progress(cfg.iterations, "stage1") as prog:
            prog.n = start
            for step in range(start, end):
                stats = tr.train_step(step)
                done = step + 1
                if done % cfg.log_every == 0 or done == cfg.iterations:
                    tr.raise_if_diverged()
                    curves.append(_curve_point(done, stats, tr.n_gaussians))
                    c = curves[-1]
                    prog.fields.update(loss=c["loss"], psnr=c["psnr"], n=tr.n_gaussians)
                if cfg.eval_every and done % cfg.eval_every == 0 and done != cfg.iterations:
                    eval_curves.append({"step": float(done), **_evaluate(tr)})
                if ckpt_path is not None and cfg.ckpt_every and done % cfg.ckpt_every == 0 and done != end:
                    save(done)
                prog.update(1)
        tr.raise_if_diverged()
        if ckpt_path is not None and end > start:
            save(end)
        metrics = _evaluate(tr)
        support = semantic_support(tr).cpu().numpy().astype("float32")
    gaussians = gaussians_to_numpy(tr.params)
    if not cfg.semantic_opacity:  # "w/o semantic opacity": the stored model renders LD with the appearance opacity
        gaussians["sem_opacities"] = gaussians["opacities"].copy()
    return Stage1Result(
        gaussians=gaussians, field_state=tr.field.state_arrays(), curves=curves,
        eval_curves=eval_curves, metrics=metrics, work_done=max(0, end - start),
        iterations_done=max(start, end), scene_scale=tr.scene_scale, levels=tuple(cfg.levels), sem_support=support,
    )  # fmt: skip
