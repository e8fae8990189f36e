"""What every benchmark script shares: the machine/version/commit record, synced timing, the table, the JSON file.

A result is only meaningful with the hardware, the library versions, the commit and the exact command that made it,
so `Report` records all of them next to the figures and `Report.finish` prints the table and writes
`<out>/<bench>.json` (default out: bench/out/, git-ignored). Timings synchronise CUDA before reading the clock
(kernels are asynchronous) and discard warm-up calls (JIT, allocator, cuBLAS heuristics).
"""

from __future__ import annotations

import argparse
import datetime as dt
import gc
import json
import math
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "bench" / "out"


# ------------------------------------------------------------------------------------------ the machine
def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def hardware(device: torch.device) -> dict[str, Any]:
    """CPU model and count, and the GPU (name, memory, capability) when the run uses CUDA."""
    hw: dict[str, Any] = {"cpu": _cpu_model(), "cpu_count": os.cpu_count(), "platform": platform.platform(),
                          "load_avg_1m": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None}
    if device.type == "cuda":
        p = torch.cuda.get_device_properties(device)
        hw.update(gpu=p.name, gpu_memory_gb=round(p.total_memory / 2**30, 1), gpu_capability=f"{p.major}.{p.minor}",
                  gpu_count=torch.cuda.device_count())
    else:
        hw["gpu"] = None
    return hw


def versions() -> dict[str, str | None]:
    """Library versions (gsplat is read from its metadata: importing it may start its CUDA JIT build)."""
    return {"python": platform.python_version(), "torch": torch.__version__, "cuda": torch.version.cuda,
            "cudnn": str(torch.backends.cudnn.version()) if torch.backends.cudnn.is_available() else None,
            "gsplat": _version("gsplat"), "open_clip": _version("open-clip-torch"),
            "segment_anything": _version("segment-anything"), "numpy": np.__version__}


def git_commit() -> dict[str, Any]:
    """HEAD and whether the tree had local changes (read-only git calls). OPENGAFF_COMMIT overrides, for copies of
    the tree without .git (such as the one a GPU machine receives)."""
    if os.environ.get("OPENGAFF_COMMIT"):
        return {"commit": os.environ["OPENGAFF_COMMIT"], "dirty": None, "source": "OPENGAFF_COMMIT"}
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, timeout=10,
                              check=True).stdout.strip()
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                                capture_output=True, text=True, timeout=30, check=True).stdout
        return {"commit": head, "dirty": bool(status.strip()), "source": "git"}
    except (OSError, subprocess.SubprocessError):
        return {"commit": "unknown", "dirty": None, "source": "none"}


# ------------------------------------------------------------------------------------------ timing
def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


@dataclass(frozen=True)
class Timing:
    """Per-call milliseconds: each repeat times `iters` back-to-back calls (so asynchronous pipelining between
    calls counts, as in a real loop) and divides."""

    ms: tuple[float, ...]  # one entry per repeat

    @property
    def median(self) -> float:
        return statistics.median(self.ms)

    @property
    def best(self) -> float:
        return min(self.ms)

    def as_dict(self) -> dict[str, Any]:
        return {"ms_median": self.median, "ms_min": self.best, "ms_repeats": list(self.ms)}


def time_fn(fn: Callable[[], object], device: torch.device, *, warmup: int, iters: int, repeats: int = 3) -> Timing:
    """Milliseconds per call of fn(), CUDA synchronised before each clock read."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        sync(device)
        t0 = time.perf_counter()
        for _ in range(iters):
            fn()
        sync(device)
        out.append((time.perf_counter() - t0) * 1e3 / iters)
    return Timing(tuple(out))


@contextmanager
def wall(device: torch.device) -> Iterator[dict[str, float]]:
    """`with wall(dev) as w: ...` -> w["s"] = synced wall seconds of the block."""
    w: dict[str, float] = {}
    sync(device)
    t0 = time.perf_counter()
    yield w
    sync(device)
    w["s"] = time.perf_counter() - t0


@contextmanager
def peak_memory(device: torch.device) -> Iterator[dict[str, float | None]]:
    """`with peak_memory(dev) as m: ...` -> m["gb"] = peak GPU memory allocated by torch in the block (None on CPU)."""
    m: dict[str, float | None] = {"gb": None, "reserved_gb": None}
    if device.type == "cuda":
        sync(device)
        gc.collect()  # what the previous block dropped is freed before the peak is reset
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)
    yield m
    if device.type == "cuda":
        sync(device)
        m["gb"] = torch.cuda.max_memory_allocated(device) / 2**30
        m["reserved_gb"] = torch.cuda.max_memory_reserved(device) / 2**30


def profile_fn(fn: Callable[[], object], device: torch.device, *, steps: int, top: int = 25) -> dict[str, Any]:
    """Where the time of `steps` calls of fn() goes: torch.profiler's operators and kernels, sorted by device
    (or, on CPU, self CPU) time, as per-call milliseconds. The answer to "where does the time go" is this
    table, not a guess; it also lands in the JSON so a run can be read later."""
    from torch.profiler import ProfilerActivity, profile

    fn()  # warm (allocator, autotuning) outside the window
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    sync(device)
    t0 = time.perf_counter()
    with profile(activities=acts) as prof:
        for _ in range(steps):
            fn()
        sync(device)
    wall_ms = (time.perf_counter() - t0) * 1e3 / steps
    cuda = device.type == "cuda"
    rows = []
    for e in prof.key_averages():
        if cuda and e.device_type != torch.autograd.DeviceType.CUDA:
            continue  # kernels only: an operator's device time is its kernels' (counted once, by kernel)
        us = getattr(e, "self_device_time_total", 0.0) if cuda else e.self_cpu_time_total
        if us > 0:
            rows.append({"name": e.key[:90], "ms_per_call": us / 1e3 / steps, "calls_per_call": e.count / steps})
    rows.sort(key=lambda r: -r["ms_per_call"])
    total = sum(r["ms_per_call"] for r in rows)
    for r in rows:
        r["share"] = r["ms_per_call"] / total if total else 0.0
    return {"steps": steps, "wall_ms_per_call": wall_ms, "busy_ms_per_call": total,
            "clock": "self device time" if cuda else "self CPU time", "top": rows[:top]}


def profile_table(title: str, prof: dict[str, Any], top: int = 15) -> str:
    lines = [f"### {title}: {prof['wall_ms_per_call']:.2f} ms/call wall, {prof['busy_ms_per_call']:.2f} ms "
             f"{prof['clock']} per call", "", "| kernel / op | ms per call | share | launches per call |",
             "|---|---:|---:|---:|"]
    for r in prof["top"][:top]:
        lines.append(f"| `{r['name']}` | {r['ms_per_call']:.3f} | {100 * r['share']:.1f}% | "
                     f"{r['calls_per_call']:.1f} |")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------ command line
def parser(description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--smoke", action="store_true", help="tiny sizes that run on a CPU in seconds (tests use this)")
    p.add_argument("--device", default="auto", help="auto (CUDA when present) | cpu | cuda | cuda:N")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="folder for <bench>.json (default bench/out)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default: 1 with --smoke, else torch's own)")
    return p


def setup(args: argparse.Namespace) -> torch.device:
    """The device, and torch's CPU threads: 1 in smoke runs, because a busy machine (tests running beside us)
    makes OpenMP's spinning threads 10-20x slower than one thread (measured on the 2-core CI machine)."""
    threads = args.threads or (1 if args.smoke else None)
    if threads:
        torch.set_num_threads(threads)
    args.threads = torch.get_num_threads()
    if args.device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(args.device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit(f"--device {args.device}: no CUDA device is available")
    return dev


# ------------------------------------------------------------------------------------------ the report
@dataclass
class Row:
    what: str
    value: float | None
    unit: str
    target: str = ""
    note: str = ""


@dataclass
class Report:
    """Rows for the table plus everything that makes the figures reproducible; `finish` prints and writes it."""

    bench: str
    device: torch.device
    argv: list[str]
    config: dict[str, Any]
    rows: list[Row] = field(default_factory=list)
    results: dict[str, Any] = field(default_factory=dict)

    def add(self, key: str, what: str, value: float | None, unit: str, target: str = "", note: str = "",
            extra: dict[str, Any] | None = None) -> None:
        """One figure: shown as a table row and stored as results[key] (with `extra` details beside it)."""
        if value is None and unit == "GB" and not note:
            note = "GPU memory: not measured on CPU"
        self.rows.append(Row(what, value, unit, target, note))
        self.results[key] = {"value": value, "unit": unit, "target": target, "what": what, "note": note,
                             **(extra or {})}

    def as_dict(self) -> dict[str, Any]:
        cmd = [Path(sys.executable).name, "-m", f"bench.{self.bench}", *self.argv]
        return {"bench": self.bench, "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
                "command": shlex.join(cmd), "process": shlex.join([sys.executable, *sys.argv]),
                "cwd": str(Path.cwd()), "device": str(self.device), "torch_threads": torch.get_num_threads(),
                "hardware": hardware(self.device), "versions": versions(), "git": git_commit(),
                "config": self.config, "results": self.results}

    def table(self) -> str:
        hw = hardware(self.device)
        where = hw["gpu"] or (f"CPU: {hw['cpu']} ({hw['cpu_count']} cores, {torch.get_num_threads()} torch threads, "
                              f"load {hw['load_avg_1m']})")
        lines = [f"## bench/{self.bench}.py on {where}", "",
                 "| what | value | unit | target | note |", "|---|---|---|---|---|"]
        for r in self.rows:
            v = "n/a" if r.value is None else f"{r.value:.4g}"
            lines.append(f"| {r.what} | {v} | {r.unit} | {r.target} | {r.note} |")
        return "\n".join(lines)

    def finish(self, out: Path) -> dict[str, Any]:
        doc = self.as_dict()
        print(self.table())
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        path = out / f"{self.bench}.json"
        path.write_text(json.dumps(_jsonable(doc), indent=2, allow_nan=False) + "\n")
        print(f"\nwrote {path}  ({doc['command']})")
        return doc


def _jsonable(x: Any) -> Any:
    """NaN/inf -> None (strict JSON), numpy scalars -> Python, tuples -> lists."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, torch.device):
        return str(x)
    return x


# ------------------------------------------------------------------------------------------ scenes
def lerf_cameras_np(n_views: int, width: int, height: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(K [V,3,3], w2c [V,4,4]) float32 of the synthetic generator's camera ring (the LERF-sized scene's)."""
    from pipeline.synth import SynthConfig, lerf_cameras

    cams = lerf_cameras(SynthConfig.lerf_large(n_views=n_views, width=width, height=height, seed=seed,
                                               eval_frames=(1,)))
    return (np.stack([c.K for c in cams]).astype(np.float32), np.stack([c.w2c for c in cams]).astype(np.float32))


def random_gaussians(n: int, K: np.ndarray, w2c: np.ndarray, width: int, height: int, sh_degree: int, seed: int,
                     device: torch.device) -> torch.nn.ParameterDict:
    """n Gaussians uniformly in the views' frusta with 3-NN scales: the same init the stage-1 trainer uses without
    sparse points (depths 0.1..2.5 x scene scale), so every bench renders the same kind of scene."""
    from pipeline.models.gaussians import init_gaussians, random_points_in_frusta, scene_scale_from_cameras

    s = scene_scale_from_cameras(w2c)
    g = torch.Generator().manual_seed(seed)
    xyz = random_points_in_frusta(K, w2c, width, height, n, 0.1 * s, 2.5 * s, g)  # [n, 3]
    rgb = torch.rand(n, 3, generator=g).numpy()
    return init_gaussians(xyz, rgb, sh_degree=sh_degree, device=device)


def finite_positive(x: float | None) -> bool:
    return x is not None and math.isfinite(x) and x > 0
