"""A tiny project root (8 views at 64x48, oracle backends, a few dozen iterations) and helpers to run the real CLI.

Everything here runs `opengaff` as a subprocess, so exit codes and stderr are exactly what a user sees. The session
fixture `graphs` runs the whole graph uninterrupted four times side by side (the reference, the second scene, and
both under two concurrent `dvc repro`); tests only ever clone those roots, never change them.
Subprocesses run single-threaded (OMP_NUM_THREADS=1): on a shared 2-core machine OpenMP's spinning threads make a
stage several times slower, and single-threaded CPU runs are also what the determinism claim is about.
"""

from __future__ import annotations

import copy
import hashlib
import os
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
EXE = BIN / "opengaff"
STAGES = ("import", "segment", "embed", "pca", "codebook", "stage1", "stage2", "query", "metrics")
STORES = ("views", "masks", "features", "pca", "codebook", "stage1", "stage2", "query")
SCENE = "tiny"
OTHER = "other"  # a second scene (another seed, the smaller "mini" profile) for the several-scenes test
NAMESPACES = ("base", "import", "segment", "embed", "pca", "codebook", "stage1", "stage2", "query", "metrics")


def synth_entry(seed: int) -> dict:
    return {"kind": "lerf", "objects": "table", "n_views": 8, "width": 64, "height": 48, "n_points": 400,
            "eval_frames": [2, 6], "seed": seed}


def tiny_doc() -> dict:
    """params.yaml of the tiny project: the repo's structure (every namespace, scenes, synth, profiles)."""
    empty = {ns: {} for ns in NAMESPACES}
    mini = copy.deepcopy(empty)
    mini["stage1"] = {"schedule": {"iterations": 10, "feature_start": 5, "ckpt_every": 5},
                      "densify": {"refine_stop_iter": 5}}
    mini["stage2"] = {"iterations": 10}
    holdout2 = copy.deepcopy(empty)  # another train/eval split: a views.zarr with other bytes
    holdout2["import"] = {"holdout_every": 2}
    return {
        "scenes": {SCENE: "tiny", OTHER: "mini"},
        "synth": {SCENE: synth_entry(0), OTHER: synth_entry(1)},
        "base": {"seed": 0, "device": "cpu"},
        "import": {"downscale": 1, "max_side": 0, "holdout_every": 4, "kind": "auto", "min_views": 2},
        "segment": {"backend": "oracle", "levels": ["default", "s", "m", "l"]},
        "embed": {"backend": "oracle", "oracle_dim": 512, "oracle_noise": 0.3},
        "pca": {"dim": 16},
        "codebook": {"k_min": 4, "k_max": 8, "n_init": 2, "max_iter": 50, "silhouette_sample": 10000},
        "stage1": {"schedule": {"iterations": 30, "feature_start": 12, "log_every": 6, "ckpt_every": 6},
                   "densify": {"refine_stop_iter": 15, "refine_start_iter": 4, "refine_every": 4,
                               "reset_every": 100000},
                   "appearance": {"sh_degree": 1, "sh_degree_interval": 10}},
        "stage2": {"iterations": 30, "n_pixels": 1024, "pool_per_view": 2048, "usage_pixels": 4096,
                   "log_every": 10, "ckpt_every": 10},
        "query": {},
        "metrics": {"protocol": "langsplat", "pictures": True},
        "profiles": {"tiny": empty, "mini": mini, "holdout2": holdout2},
    }


def write_params(root: Path, doc: dict) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    p = root / "params.yaml"
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    return p


def env() -> dict:
    e = dict(os.environ, OPENGAFF_PLAIN_PROGRESS="1", HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1",
             OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", DVC_NO_ANALYTICS="1", PYTHONDONTWRITEBYTECODE="1")
    e["PATH"] = f"{BIN}{os.pathsep}{e.get('PATH', '')}"
    return e


def cli(root: Path, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """`opengaff ARGS` in `root` (default --params params.yaml --root .), as a user would type it."""
    return subprocess.run([str(EXE), *args], cwd=root, env=env(), capture_output=True, text=True, timeout=timeout)


def ok(r: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    assert r.returncode == 0, f"{r.args} -> {r.returncode}\n{r.stderr[-3000:]}"
    return r


def start(root: Path, *args: str, wrapper: Path | None = None, fault: str | None = None) -> subprocess.Popen:
    """Start `opengaff ARGS` (or the fault-injecting wrapper) without waiting; stdout/stderr go to files."""
    cmd = [str(EXE), *args] if wrapper is None else [sys.executable, str(wrapper), fault or "none", *args]
    log = root / f".log-{args[0]}-{time.monotonic_ns()}"
    f = open(log, "w+")
    p = subprocess.Popen(cmd, cwd=root, env=env(), stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
    p.log_path = log  # type: ignore[attr-defined]
    p.log_file = f  # type: ignore[attr-defined]
    return p


def output_of(p: subprocess.Popen) -> str:
    p.log_file.flush()  # type: ignore[attr-defined]
    text = Path(p.log_path).read_text()  # type: ignore[attr-defined]
    p.log_file.close()  # type: ignore[attr-defined]
    Path(p.log_path).unlink()  # type: ignore[attr-defined]
    return text


def sigkill(p: subprocess.Popen) -> None:
    try:
        os.kill(p.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    p.wait(timeout=60)


def wait_for(cond: Callable[[], bool], p: subprocess.Popen, timeout: float = 240, poll: float = 0.002) -> bool:
    """Poll `cond` until it holds (True) or the process exits / times out (False)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if cond():
            return True
        if p.poll() is not None:
            return cond()
        time.sleep(poll)
    return False


def run_graph(root: Path, scene: str = SCENE, stages: tuple[str, ...] = ("synth", *STAGES)) -> dict[str, str]:
    """Run the stages one after the other; returns each stage's stderr."""
    logs = {}
    for s in stages:
        logs[s] = ok(cli(root, s, scene)).stderr
    return logs


# ------------------------------------------------------------------------------------------------ hashing

def hash_tree(path: Path) -> dict[str, str]:
    """relative file path -> sha256 of every file under `path` (or of `path` itself if it is a file)."""
    path = Path(path)
    if path.is_file():
        return {".": hashlib.sha256(path.read_bytes()).hexdigest()}
    out = {}
    for p in sorted(path.rglob("*")):
        if p.is_file():
            out[p.relative_to(path).as_posix()] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def snapshot(root: Path, scene: str = SCENE) -> dict[str, dict[str, str]]:
    """Hashes of everything a scene's graph writes: the synthetic scene, every store, PLY, plots, pictures,
    metrics JSON. Keys are stable names ("store:stage1", "metrics:tiny.json", ...); absent outputs are absent."""
    art = root / "data" / "artifacts" / scene
    snap: dict[str, dict[str, str]] = {}
    if (root / "data" / "scenes" / scene).is_dir():
        snap["scene"] = hash_tree(root / "data" / "scenes" / scene)
    for s in STORES:
        if (art / f"{s}.zarr").is_dir():
            snap[f"store:{s}"] = hash_tree(art / f"{s}.zarr")
    for name in ("stage1.ply", "plots", "pictures"):
        if (art / name).exists():
            snap[name] = hash_tree(art / name)
    for m in sorted((root / "data" / "metrics").glob(f"{scene}.*json")):
        snap[f"metrics:{m.name}"] = hash_tree(m)
    return snap


def diff_snapshots(a: dict[str, dict[str, str]], b: dict[str, dict[str, str]]) -> list[str]:
    """Human-readable list of differences (empty when identical)."""
    out = []
    for k in sorted(set(a) | set(b)):
        if k not in a or k not in b:
            out.append(f"{k}: only in {'first' if k in a else 'second'}")
            continue
        files = sorted(set(a[k]) | set(b[k]))
        bad = [f for f in files if a[k].get(f) != b[k].get(f)]
        if bad:
            out.append(f"{k}: {len(bad)} file(s) differ, e.g. {bad[:4]}")
    return out


def assert_same(a: dict, b: dict, keys: tuple[str, ...] | None = None) -> None:
    if keys is not None:
        a, b = {k: a[k] for k in keys if k in a}, {k: b[k] for k in keys if k in b}
        missing = [k for k in keys if k not in a or k not in b]
        assert not missing, f"outputs missing: {missing}"
    d = diff_snapshots(a, b)
    assert not d, "\n".join(d)


def leftovers(folder: Path) -> list[str]:
    """Hidden temporaries (`.NAME.zarr.tmp-PID`, `.NAME.zarr.old-PID`) left in an artifact folder."""
    return sorted(p.name for p in Path(folder).glob(".*") if ".tmp" in p.name or ".old" in p.name)


def clone_root(src: Path, dst: Path, with_checkpoints: bool = False) -> Path:
    """A private copy of a project root (params + data), so a test can break it freely."""
    dst.mkdir(parents=True, exist_ok=True)
    shutil.copy2(src / "params.yaml", dst / "params.yaml")
    ignore = None if with_checkpoints else shutil.ignore_patterns("checkpoints")
    shutil.copytree(src / "data", dst / "data", ignore=ignore, symlinks=True)
    return dst


# ------------------------------------------------------------------------------------------------ faults

FAULTY = r'''
"""Run `opengaff ARGS` and SIGKILL the process at a chosen point: python faulty.py SPEC ARGS...

SPEC is KIND:N (N-th occurrence, 1-based):
  item_save:N      after the N-th per-view checkpoint of segment/embed is saved
  stage2_ckpt:N    after the N-th stage-2 checkpoint file is saved
  store_write:N    after the N-th field is written into the temporary store (a torn temporary store)
  commit:N         at the start of the N-th StoreWriter.commit (all fields written, nothing renamed)
  store_replace:N  after the N-th os.replace inside pipeline.core.store (1: old store moved aside, 2: new in place)
  stall_write:N    not a kill: after the N-th field write, create ./.stalled and wait for ./.go (120 s at most)
  picture:N        after the N-th PNG picture is saved (metrics)
  enospc:N         not a kill: the N-th file opened for writing whose name holds "stage1_ckpt.pt" is created,
                   but its writes go to /dev/full, so the kernel answers ENOSPC ("no space left on device")
SIGKILL runs no handler, no `finally`, no atexit: the same as `kill -9` or the OOM killer.
"""
import os, signal, sys, time, types

kind, _, n = sys.argv[1].partition(":")
n = int(n or 1)
count = [0]


def hit():
    count[0] += 1
    if count[0] >= n:
        sys.stderr.flush()
        os.kill(os.getpid(), signal.SIGKILL)


def after(obj, name):
    orig = getattr(obj, name)

    def wrapped(*a, **k):
        r = orig(*a, **k)
        hit()
        return r

    setattr(obj, name, wrapped)


if kind == "item_save":
    from pipeline.core import resume
    after(resume.ItemCheckpoints, "save")
elif kind == "stage2_ckpt":
    from pipeline.train import stage2
    after(stage2, "save_checkpoint")
elif kind == "store_write":
    from pipeline.core import store
    after(store.StoreWriter, "write")
elif kind == "commit":
    from pipeline.core import store
    orig_commit = store.StoreWriter.commit

    def commit(self):
        hit()
        return orig_commit(self)

    store.StoreWriter.commit = commit
elif kind == "store_replace":
    from pipeline.core import store
    real_os = store.os
    proxy = types.ModuleType("os")
    proxy.__dict__.update(real_os.__dict__)

    def replace(a, b):
        real_os.replace(a, b)
        hit()

    proxy.replace = replace
    store.os = proxy
elif kind == "stall_write":
    from pipeline.core import store
    orig_write = store.StoreWriter.write

    def write(self, name, data):
        orig_write(self, name, data)
        count[0] += 1
        if count[0] == n:
            open(".stalled", "w").close()
            t0 = time.monotonic()
            while not os.path.exists(".go") and time.monotonic() - t0 < 120:
                time.sleep(0.02)

    store.StoreWriter.write = write
elif kind == "picture":
    from pipeline.core import viz
    after(viz, "save_png")
elif kind == "enospc":
    import builtins
    real_open = builtins.open

    def full_open(file, mode="r", *a, **k):
        if isinstance(file, (str, os.PathLike)) and "stage1_ckpt.pt" in os.fspath(file) and "w" in mode:
            count[0] += 1
            if count[0] == n:
                real_open(file, mode, *a, **k).close()  # the temporary exists, as on a disk that fills up
                return real_open("/dev/full", mode, *a, **k)
        return real_open(file, mode, *a, **k)

    builtins.open = full_open
elif kind != "none":
    raise SystemExit(f"faulty.py: unknown fault {kind!r}")

from pipeline.cli import main

main(sys.argv[2:])
'''


@pytest.fixture(scope="session")
def faulty(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("faulty") / "faulty.py"
    p.write_text(FAULTY)
    return p


# ------------------------------------------------------------------------------------------------ the reference

class Reference:
    """One uninterrupted sequential run of a scene's whole graph (read-only: clone it to change anything)."""

    def __init__(self, root: Path, scene: str, logs: dict[str, str], seconds: float):
        self.root, self.scene, self.logs, self.seconds = root, scene, logs, seconds
        self.snap = snapshot(root, scene)

    def clone(self, dst: Path, with_checkpoints: bool = False) -> Path:
        return clone_root(self.root, dst, with_checkpoints)


def dvc_yaml() -> dict:
    """The repo's dvc.yaml for a temporary workspace: its `opengaff` stages with their params, outs, metrics and
    plots, and only their data dependencies (the code folders it also declares are not in the workspace)."""
    src = yaml.safe_load((REPO / "dvc.yaml").read_text())
    stages = {}
    for name, st in src["stages"].items():
        body = dict(st.get("do", st))
        if not str(body.get("cmd", "")).startswith("opengaff "):
            continue
        deps = [d for d in body.get("deps", []) if isinstance(d, str) and d.startswith("data/")]
        body.pop("deps", None)
        if deps:
            body["deps"] = deps
        stages[name] = {**{k: v for k, v in st.items() if k != "do"}, "do": body} if "do" in st else body
    assert {"synth", "import", "stage1", "metrics"} <= set(stages)
    return {"stages": stages}


@dataclass(frozen=True)
class Workspace:
    """A DVC workspace where `dvc repro metrics@SCENE` and `dvc repro metrics@OTHER` ran at the same time."""

    root: Path
    returncodes: dict[str, int]
    outputs: dict[str, str]


def _start_workspace(root: Path) -> dict[str, subprocess.Popen]:
    write_params(root, tiny_doc())
    (root / "dvc.yaml").write_text(yaml.safe_dump(dvc_yaml(), sort_keys=False))
    r = subprocess.run([str(BIN / "dvc"), "init", "--no-scm", "-q"], cwd=root, env=env(), capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    return {sc: subprocess.Popen([str(BIN / "dvc"), "repro", f"metrics@{sc}"], cwd=root, env=env(),
                                 stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            for sc in (SCENE, OTHER)}


@dataclass(frozen=True)
class Graphs:
    reference: Reference  # SCENE alone (CLI): what every fault / bad-input test clones and compares with
    other: Reference  # OTHER alone (CLI): the sequential baseline of the several-scenes test
    workspace: Workspace  # SCENE and OTHER at the same time (dvc): the second run of SCENE, and the parallel one


def _build(root: Path, scene: str) -> Reference:
    write_params(root, tiny_doc())
    t0 = time.monotonic()
    logs = run_graph(root, scene)
    ref = Reference(root, scene, logs, time.monotonic() - t0)
    ck = root / "data" / "checkpoints" / scene
    assert not ck.exists() or not [p for p in ck.rglob("*") if p.is_file()], "checkpoints left after a run"
    return ref


@pytest.fixture(scope="session")
def graphs(tmp_path_factory) -> Graphs:
    """Four uninterrupted runs of a scene graph side by side, each single-threaded in its own process: SCENE and
    OTHER one stage after the other with the CLI in two roots, and both again under two concurrent `dvc repro`
    in a third (two cores finish the four in about the time of two in a row)."""
    ws = tmp_path_factory.mktemp("workspace")
    procs = _start_workspace(ws)
    try:
        with ThreadPoolExecutor(max_workers=2) as ex:
            futs = {k: ex.submit(_build, tmp_path_factory.mktemp(k), sc)
                    for k, sc in (("reference", SCENE), ("other", OTHER))}
            built = {k: f.result() for k, f in futs.items()}
        outs = {sc: p.communicate(timeout=900)[0] for sc, p in procs.items()}
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
    g = Graphs(**built, workspace=Workspace(ws, {sc: p.returncode for sc, p in procs.items()}, outs))
    assert set(g.reference.snap) >= {"scene", *(f"store:{s}" for s in STORES), "stage1.ply", "metrics:tiny.json"}
    return g


@pytest.fixture(scope="session")
def reference(graphs) -> Reference:
    return graphs.reference
