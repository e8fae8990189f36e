"""`opengaff batch`: Ray tasks (a local instance with 2 CPUs) against a local-directory DVC remote, in a throwaway
git repository holding this project's code with tiny scenes.

One module fixture runs the CLI three times, as a user would: (1) three scenes, one of them broken and one whose
stage-1 process group the test SIGKILLs mid-stage; (2) the rerun, which completes the killed scene and restores
everything else; (3) a third run, which must execute nothing. Every claim is read from DVC's own output ("Running
stage" / "is cached - skipping run") or from the remote's files, never from timing.
"""

from __future__ import annotations

import copy
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml

pytest.importorskip("ray")

from tests.reliability.conftest import BIN, EXE, NAMESPACES, env, synth_entry, tiny_doc  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
GOOD, BROKEN, VICTIM = "tiny", "broken", "victim"
CODE = ("pipeline", "stages", "dvc.yaml", ".dvc/config", ".dvcignore", ".gitignore", "data/scenes/.gitignore")
_GRAPH = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
STAGES = tuple(_GRAPH)  # every stage is per scene
# DVC writes no run-cache entry for a stage with a `cache: false` output that is neither a metric nor a plot
# (dvc/stage/__init__.py: run_cache=... not no_cache_outs): such a stage would run again every time (none is left)
NOCACHE = {name for name, st in _GRAPH.items() for o in st["do"].get("outs", [])
           if isinstance(o, dict) and any(v.get("cache") is False for v in o.values())}
CACHED = len(STAGES) - len(NOCACHE)


def project_doc() -> dict:
    """The tiny params: `tiny` (the reliability tests' scene), `broken` (a wrong type in its import settings) and
    `victim` (stage 1 long enough to be killed after its first checkpoint)."""
    doc = tiny_doc()
    empty = {ns: {} for ns in NAMESPACES}
    broken = copy.deepcopy(empty)
    broken["import"] = {"holdout_every": "often"}
    victim = copy.deepcopy(empty)
    victim["stage1"] = {"schedule": {"ckpt_every": 3}}  # 30 iterations, a checkpoint every 3: the kill lands mid-stage
    victim["stage2"] = {"iterations": 10}
    doc["scenes"] = {GOOD: "tiny", BROKEN: "broken", VICTIM: "victim"}
    doc["synth"] = {GOOD: synth_entry(0), BROKEN: synth_entry(2), VICTIM: synth_entry(1)}
    doc["profiles"] = {"tiny": empty, "broken": broken, "victim": victim}
    return doc


def _git(cwd: Path, *args: str) -> str:
    r = subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=cwd, capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr
    return r.stdout


def make_project(dst: Path, doc: dict | None = None) -> Path:
    """A git repository with this project's code (as it is on disk) and tiny params (`project_doc()`), committed."""
    for rel in CODE:
        src = ROOT / rel
        if src.is_dir():
            shutil.copytree(src, dst / rel, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst / rel)
    (dst / "params.yaml").write_text(yaml.safe_dump(doc or project_doc(), sort_keys=False))
    _git(dst, "init", "-q")
    _git(dst, "add", "-A")
    _git(dst, "commit", "-q", "-m", "tiny project")
    return dst


def _batch_env() -> dict:
    e = env()
    e["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [e.get("PYTHONPATH")])])  # this tree's pipeline
    e["RAY_USAGE_STATS_ENABLED"] = "0"
    return e


def batch(ws: Path, scenes: list[str], kill_stage1_of: str | None = None) -> subprocess.CompletedProcess:
    """`opengaff batch --address local --cpus 2`; with `kill_stage1_of`, SIGKILL that scene's `dvc repro` process
    group once its stage 1 has saved a checkpoint (from outside, as `kill -9` or a lost node would)."""
    cmd = [str(EXE), "batch", "--scenes", ",".join(scenes), "--address", "local", "--cpus", "2"]
    p = subprocess.Popen(cmd, cwd=ws, env=_batch_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    killed: list[int] = []
    if kill_stage1_of:
        threading.Thread(target=_killer, args=(p, kill_stage1_of, killed), daemon=True).start()
    out, _ = p.communicate(timeout=600)
    if kill_stage1_of:
        assert killed, f"stage1@{kill_stage1_of} was never seen mid-stage:\n{out[-3000:]}"
    return subprocess.CompletedProcess(cmd, p.returncode, out, "")


def _stage_pids(scene: str, stage: str) -> list[int]:
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                argv = (d / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if b"opengaff" in b" ".join(argv[:2]) and stage.encode() in argv and scene.encode() in argv:
                pids.append(int(d.name))
    return pids


def _killer(p: subprocess.Popen, scene: str, killed: list[int]) -> None:
    t0 = time.monotonic()
    while p.poll() is None and time.monotonic() - t0 < 500:
        for pid in _stage_pids(scene, "stage1"):
            try:
                ck = Path(os.readlink(f"/proc/{pid}/cwd")) / "data" / "checkpoints" / scene / "stage1"
                if ck.is_dir() and any(ck.rglob("*")):
                    os.killpg(os.getpgid(pid), signal.SIGKILL)  # dvc, its shell and the stage
                    killed.append(pid)
                    return
            except (OSError, ProcessLookupError):
                pass
        time.sleep(0.01)


def _dvc(ws: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / "dvc"), *args], cwd=ws, env=env(), capture_output=True, text=True, timeout=300)


def remote_problems(remote: Path) -> list[str]:
    """Run-cache entries in the remote whose outputs are not all there (a dir output: its listing and every file)."""
    def obj(md5: str) -> Path:
        return remote / "files" / "md5" / md5[:2] / md5[2:]

    bad = []
    for entry in sorted((remote / "runs").glob("*/*/*")):
        for out in yaml.safe_load(entry.read_text()).get("outs", []):
            md5 = out["md5"]
            if not obj(md5).is_file():
                bad.append(f"{entry.name}: {out['path']} ({md5}) missing")
            elif md5.endswith(".dir"):
                bad += [f"{entry.name}: {out['path']}/{f['relpath']} missing"
                        for f in json.loads(obj(md5).read_text()) if not obj(f["md5"]).is_file()]
    return bad


def stale_lock(ws: Path, scene: str) -> None:
    """What a fresh clone looks like: no outputs, and a dvc.lock (committed from a run nobody pushed) that records
    for codebook@SCENE, deps unchanged, an output the remote does not have."""
    shutil.rmtree(ws / "data" / "artifacts" / scene)
    lock = yaml.safe_load((ws / "dvc.lock").read_text())
    lock["stages"][f"codebook@{scene}"]["outs"][0]["md5"] = "0" * 32 + ".dir"
    (ws / "dvc.lock").write_text(yaml.safe_dump(lock, sort_keys=False))


@dataclass
class Runs:
    ws: Path
    remote: Path
    first: subprocess.CompletedProcess
    remote_after_kill: list[str]
    entries_after_kill: int
    second: subprocess.CompletedProcess
    third: subprocess.CompletedProcess


def _scene_line(out: str, scene: str) -> str:
    lines = [ln for ln in out.splitlines() if ln.startswith("[") and f"] {scene}: " in ln]
    assert len(lines) == 1, out[-4000:]
    return lines[0]


def _ran(out: str, scene: str) -> set[str]:
    """Stages of `scene` a task ran (the task's progress lines, forwarded by Ray)."""
    return {ln.split(f"{scene}: ")[1].split()[0].split("@")[0] for ln in out.splitlines()
            if f"{scene}: " in ln and ln.rstrip().endswith(" running") and f"@{scene}" in ln}


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Runs:
    base = tmp_path_factory.mktemp("batch")
    ws = make_project(base / "ws")
    remote = base / "remote"
    r = _dvc(ws, "remote", "add", "-d", "--local", "shared", str(remote))
    assert r.returncode == 0, r.stderr
    first = batch(ws, [GOOD, BROKEN, VICTIM], kill_stage1_of=VICTIM)
    after_kill = remote_problems(remote)
    n_entries = len(list((remote / "runs").glob("*/*/*")))
    stale_lock(ws, GOOD)
    second = batch(ws, [GOOD, VICTIM])
    third = batch(ws, [GOOD, VICTIM])
    return Runs(ws, remote, first, after_kill, n_entries, second, third)


@pytest.mark.slow
def test_broken_scene_fails_alone_with_a_clear_message(runs):
    out = runs.first.stdout
    assert runs.first.returncode == 1, out[-4000:]
    assert "done in" in _scene_line(out, GOOD)
    line = _scene_line(out, BROKEN)
    assert "FAILED" in line and "@broken'" in line and "import.holdout_every: expected an integer" in line, line
    assert _ran(out, GOOD) == set(STAGES)  # the good scene ran whole, beside the failures


@pytest.mark.slow
def test_killed_task_leaves_the_remote_consistent(runs):
    out = runs.first.stdout
    line = _scene_line(out, VICTIM)
    assert "FAILED" in line and "killed by signal 9 in stage stage1@victim" in line, line
    assert runs.remote_after_kill == [], runs.remote_after_kill
    # what the victim finished before the kill is in the remote: the stages before stage 1 plus the good scene's
    assert runs.entries_after_kill >= len(STAGES) + 5, runs.entries_after_kill


@pytest.mark.slow
def test_rerun_completes_the_killed_scene_from_the_remote(runs):
    out = runs.second.stdout
    assert runs.second.returncode == 0, out[-4000:]
    assert _ran(out, GOOD) == NOCACHE  # already in the remote: nothing rerun that DVC could restore
    # stage 1 and what follows it run again (codebook too, had DVC ordered it after stage 1); the rest is restored
    ran = _ran(out, VICTIM)
    assert {"stage1", "stage2", "query", "metrics"} <= ran <= {"codebook", "stage1", "stage2", "query", "metrics",
                                                               *NOCACHE}, out
    assert f"{len(ran)} stage(s) run, {len(STAGES) - len(ran)} restored" in _scene_line(out, VICTIM)
    assert remote_problems(runs.remote) == []


@pytest.mark.slow
def test_workspace_is_restored_without_recomputation(runs):
    # the second run's workspace has a stale lock entry and no outputs for GOOD (stale_lock): restored all the same
    for r, k in ((runs.first, 1), (runs.second, 2)):
        want = f"workspace: {k * CACHED} stage(s) restored from the run-cache, {k * len(NOCACHE)} run"
        assert want in r.stdout, r.stdout[-4000:]
    st = _dvc(runs.ws, "status", "--json", f"metrics@{GOOD}", f"metrics@{VICTIM}", "--with-deps")
    assert st.returncode == 0 and json.loads(st.stdout or "{}") == {}, st.stdout + st.stderr
    shown = _dvc(runs.ws, "metrics", "show", "--json")
    assert shown.returncode == 0, shown.stderr
    files = json.loads(shown.stdout)[""]["data"]
    assert {f"data/metrics/{s}.json" for s in (GOOD, VICTIM)} <= set(files), sorted(files)


@pytest.mark.slow
def test_third_run_executes_nothing(runs):
    out = runs.third.stdout
    assert runs.third.returncode == 0, out[-4000:]
    for s in (GOOD, VICTIM):
        line = _scene_line(out, s)
        assert _ran(out, s) == NOCACHE and f"{len(NOCACHE)} stage(s) run, {CACHED} restored" in line, out
    assert f"workspace: {2 * CACHED} stage(s) restored from the run-cache, {2 * len(NOCACHE)} run" in out, out


def test_bad_scene_and_missing_ray_are_one_line_errors(tmp_path, monkeypatch):
    ws = make_project(tmp_path / "ws")
    assert _dvc(ws, "remote", "add", "-d", "--local", "shared", str(tmp_path / "remote")).returncode == 0
    r = subprocess.run([str(EXE), "batch", "--scenes", "nope", "--address", "local"], cwd=ws, env=_batch_env(),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.strip() == (
        "opengaff: error: params.yaml: scenes: no scene 'nope' (have: tiny, broken, victim)"), r.stderr
    from pipeline import batch as mod

    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(mod.BatchError, match=r"pip install -e '\.\[cluster\]'"):
        mod.run_batch(ws, [GOOD], address="local")

