"""`opengaff batch`: many scenes on many machines, composed from Ray (dispatch) and DVC's run-cache (results).

Nothing here schedules, queues or stores: Ray places one task per scene (with `num_gpus` when the scene runs on
CUDA), and DVC's content-addressed cache and run-cache are the result store. Each task clones the current git
commit into a scratch directory, runs `dvc repro --pull metrics@SCENE` there (a stage already in the remote's
run-cache is restored, not rerun) and pushes what it made to the shared DVC remote. The driver then runs
`dvc repro --pull` in the user's workspace, where every stage comes back from the run-cache with no
recomputation. A scene that fails is reported with its log tail; the others go on.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.core.errors import OpenGaffError, ParamError

TAIL_LINES = 25  # lines of a failed scene's log shown in the report
_RAN = re.compile(r"^Running stage '([^']+)'")
_RESTORED = re.compile(r"^Stage '([^']+)' is cached - skipping run")
_UNCHANGED = re.compile(r"^Stage '([^']+)' didn't change, skipping")
# files a `dvc repro` in the workspace rewrites: they may differ from the commit without changing any stage hash
_OWN_OUTPUTS = re.compile(r"^(dvc\.lock|data/metrics/.*|(.*/)?\.gitignore)$")


class BatchError(OpenGaffError):
    """The batch cannot start (no Ray, no remote, uncommitted changes, not a git repository)."""

    exit_code = 2


@dataclass(frozen=True)
class SceneTask:
    """What one Ray task needs: everything is sent by value, so a worker on another machine needs no workspace."""

    scene: str
    git_url: str  # where the worker clones from: a path (one box, NFS) or any URL git understands
    commit: str
    remote: str  # DVC remote name, configured in the clone as its default
    remote_conf: dict  # that remote's section of the workspace's DVC config (paths made absolute)
    scratch: str | None = None  # parent of the clone (default: the worker's TMPDIR)


@dataclass
class SceneResult:
    scene: str
    ok: bool
    ran: list[str] = field(default_factory=list)  # stages computed by this task
    restored: list[str] = field(default_factory=list)  # stages restored from the remote's run-cache
    seconds: float = 0.0
    message: str = ""  # one line: why it failed
    tail: list[str] = field(default_factory=list)  # the last lines of its log, when it failed

    def summary(self) -> str:
        counts = f"{len(self.ran)} stage(s) run, {len(self.restored)} restored from the remote"
        if self.ok:
            return f"{self.scene}: done in {self.seconds:.0f} s ({counts})"
        return f"{self.scene}: FAILED after {self.seconds:.0f} s ({counts}): {self.message}"


def _env(checkout: Path | None = None) -> dict:
    """The environment of a stage: this interpreter's bin first (dvc, opengaff), the clone's code on PYTHONPATH so
    the code that runs is the code the run-cache keys were computed from (not an editable install elsewhere)."""
    env = dict(os.environ, DVC_NO_ANALYTICS="1", OPENGAFF_PLAIN_PROGRESS="1", HF_HUB_OFFLINE="1",
               TRANSFORMERS_OFFLINE="1", PYTHONUNBUFFERED="1")
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    if checkout is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(checkout), *filter(None, [os.environ.get("PYTHONPATH")])])
    return env


def _git(cwd: Path, *args: str) -> str:
    r = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True)
    if r.returncode != 0:
        raise BatchError(f"git {' '.join(args)} in {cwd}: {(r.stderr.strip() or r.stdout.strip()).splitlines()[-1:]}")
    return r.stdout.strip()


def _dvc_bin() -> str:
    return str(Path(sys.executable).parent / "dvc")


# ------------------------------------------------------------------------------------------------ the task


def _configure_remote(checkout: Path, name: str, conf: dict) -> None:
    """The workspace's remote, written into the clone's (untracked) config.local as its default remote: `dvc repro
    --pull` only ever pulls from the default remote."""
    from dvc.config import Config

    cfg = Config(dvc_dir=str(checkout / ".dvc"), validate=False)
    with cfg.edit("local", validate=False) as c:
        c.setdefault("remote", {})[name] = dict(conf)
        c.setdefault("core", {})["remote"] = name


def _run_entries(checkout: Path) -> list[tuple[str, str]]:
    """(key, value) of every run-cache entry in the clone's cache (.dvc/cache/runs/<kk>/<key>/<value>)."""
    runs = checkout / ".dvc" / "cache" / "runs"
    return sorted((p.parent.name, p.name) for p in runs.glob("*/*/*") if p.is_file()) if runs.is_dir() else []


def _scene_entries(checkout: Path, scene: str) -> list[tuple[str, str]]:
    """The run-cache entries of `scene`'s stages (their command is `opengaff STAGE SCENE ...`); the clone also
    holds every other entry it pulled from the remote."""
    import yaml

    runs = checkout / ".dvc" / "cache" / "runs"
    out = []
    for key, value in _run_entries(checkout):
        cmd = str((yaml.safe_load((runs / key[:2] / key / value).read_text()) or {}).get("cmd", "")).split()
        if cmd[:1] == ["opengaff"] and cmd[2:3] == [scene]:
            out.append((key, value))
    return out


def push_results(checkout: Path, remote: str, scene: str) -> int:
    """Push `scene`'s run-cache to `remote`: first every object its entries name (cached outputs and the
    `cache: false` metrics/plots DVC keeps in the run-cache), then the entries. In that order, a remote never holds
    an entry whose outputs are missing, whenever the push is cut off. Returns the number of entries."""
    from dvc.repo import Repo

    entries = _scene_entries(checkout, scene)
    if not entries:
        return 0
    cwd = os.getcwd()
    os.chdir(checkout)  # DVC builds the entries' stages relative to the working directory
    try:
        with Repo(str(checkout)) as repo:
            for _odb, objs in repo.stage_cache.get_used_objs(entries).items():
                if objs:
                    repo.cloud.push(objs, remote=remote)
            # this scene's entries only, and only those the remote lacks: an entry another task may be reading is
            # never rewritten (DVC's own `push --run-cache` copies every local entry, the pulled ones too)
            from dvc import fs as dvc_fs

            odb = repo.cloud.get_remote_odb(remote, "push --run-cache", hash_name="md5-dos2unix")
            local = repo.cache.legacy
            for key, value in entries:
                rel = ("runs", key[:2], key, value)
                dst = odb.fs.join(odb.path, *rel)
                if not odb.fs.exists(dst):
                    dvc_fs.generic.copy(local.fs, local.fs.join(local.path, *rel), odb.fs, dst)
    finally:
        os.chdir(cwd)
    return len(entries)


def _failure_line(lines: list[str], rc: int) -> str:
    """The most telling line of a failed `dvc repro`: the stage's own one-line error, else DVC's."""
    own = [ln for ln in lines if ln.startswith("opengaff") and ": error: " in ln]
    dvc = [ln for ln in lines if ln.startswith("ERROR:")]
    if own and dvc:
        return f"{dvc[-1].removeprefix('ERROR: ').split(' - ')[0]} - {own[-1]}"
    if own or dvc:
        return (own or dvc)[-1].removeprefix("ERROR: ")
    running = [m.group(1) for ln in lines if (m := _RAN.match(ln))]
    where = f" in stage {running[-1]}" if running else ""
    return f"dvc repro killed by signal {-rc}{where}" if rc < 0 else f"dvc repro exited with {rc}{where}"


def run_scene(task: SceneTask, echo=print) -> SceneResult:
    """One scene in its own clone of `task.commit`: `dvc repro --pull metrics@SCENE`, then push what it made (also
    when it failed: the stages that finished are then restored, not rerun, next time). Runs inside a Ray task;
    a plain function so that it is testable without Ray."""
    t0 = time.monotonic()
    res = SceneResult(task.scene, ok=False)
    tail: deque[str] = deque(maxlen=200)
    work = Path(tempfile.mkdtemp(prefix=f"opengaff-batch-{task.scene}-", dir=task.scratch))
    checkout = work / "repo"
    try:
        r = subprocess.run(["git", "clone", "-q", "--no-checkout", task.git_url, str(checkout)],
                           capture_output=True, text=True)
        if r.returncode == 0:
            r = subprocess.run(["git", "-c", "advice.detachedHead=false", "checkout", "-q", "--detach",
                                task.commit], cwd=checkout, capture_output=True, text=True)
        if r.returncode != 0:
            res.message = f"cannot check out commit {task.commit[:12]} from {task.git_url} (is it pushed there?)"
            res.tail = (r.stderr or r.stdout).strip().splitlines()[-TAIL_LINES:]
            return res
        # no lock file: every stage of this scene is looked up in the run-cache (restored or run), and the lock
        # left behind names exactly this scene's stages, which is what gets pushed
        (checkout / "dvc.lock").unlink(missing_ok=True)
        _configure_remote(checkout, task.remote, task.remote_conf)
        echo(f"{task.scene}: started in {checkout}")
        proc = subprocess.Popen([_dvc_bin(), "repro", "--pull", f"metrics@{task.scene}"], cwd=checkout,
                                env=_env(checkout), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                start_new_session=True)  # its own process group: a kill takes the stage along
        try:
            for line in proc.stdout:  # type: ignore[union-attr]
                line = line.rstrip("\n")
                tail.append(line)
                for pat, lst, word in ((_RAN, res.ran, "running"), (_RESTORED, res.restored, "restored")):
                    m = pat.match(line)
                    if m:
                        lst.append(m.group(1))
                        echo(f"{task.scene}: {m.group(1)} {word}")
            rc = proc.wait()
        except BaseException:
            os.killpg(proc.pid, signal.SIGKILL)
            raise
        try:
            n = push_results(checkout, task.remote, task.scene)
            echo(f"{task.scene}: pushed {n} run-cache entr{'y' if n == 1 else 'ies'} to remote {task.remote!r}")
        except Exception as e:  # noqa: BLE001 - a push that fails is this scene's failure, not the batch's
            if rc == 0:
                rc, tail = 1, deque([*tail, f"push to remote {task.remote!r} failed: {e}"])
        res.ok = rc == 0
        if not res.ok:
            res.message = _failure_line(list(tail), rc)
            res.tail = list(tail)[-TAIL_LINES:]
        return res
    finally:
        res.seconds = time.monotonic() - t0
        shutil.rmtree(work, ignore_errors=True)


# ------------------------------------------------------------------------------------------------ the driver


def _ray():
    try:
        import ray
    except ImportError:
        raise BatchError("opengaff batch needs Ray: pip install -e '.[cluster]'") from None
    return ray


def check_workspace(root: Path) -> tuple[Path, str]:
    """The git top level and HEAD commit; refuses uncommitted changes to tracked files (the tasks run the commit,
    so changed code or params would make the workspace's stages differ from what the tasks computed)."""
    top = Path(_git(root, "rev-parse", "--show-toplevel"))
    commit = _git(top, "rev-parse", "HEAD")
    changed = []
    for line in _git(top, "status", "--porcelain", "--untracked-files=no").splitlines():
        path = line[3:].split(" -> ")[-1].strip('"')
        if not _OWN_OUTPUTS.match(path):
            changed.append(path)
    if changed:
        raise BatchError(f"{changed[0]}: uncommitted change ({len(changed)} file(s)); batch runs commit "
                         f"{commit[:12]}, so commit or stash first")
    return top, commit


def remote_config(root: Path, name: str | None) -> tuple[str, dict]:
    """The DVC remote's name and config section (relative local paths resolved against the config file)."""
    from dvc.repo import Repo

    with Repo(str(root)) as repo:
        conf = repo.config
        remotes = dict(conf.get("remote", {}))
        name = name or conf["core"].get("remote")
    if not name:
        raise ParamError(".dvc/config: no default DVC remote; add one (`dvc remote add -d NAME URL`) or pass --remote")
    if name not in remotes:
        raise ParamError(f".dvc/config: remote.{name}: no such DVC remote (have: {', '.join(remotes) or 'none'})")
    return name, {k: (str(v) if k == "url" else v) for k, v in remotes[name].items()}


def scene_gpus(root: Path, scenes: list[str] | None, gpus_per_scene: float, cluster_gpus: float) -> dict[str, float]:
    """scene -> num_gpus for its task: `gpus_per_scene` when its profile's base.device is CUDA (or `auto` on a
    cluster that has GPUs), else 0. Unknown scene names are a parameter error."""
    from pipeline.core.params import ParamsFile

    pf = ParamsFile.load(root / "params.yaml")
    known = pf.scenes()
    names = scenes or list(known)
    bad = [s for s in names if s not in known]
    if bad:
        raise ParamError(f"params.yaml: scenes: no scene {bad[0]!r} (have: {', '.join(known)})")
    out = {}
    for s in names:
        dev = pf.base(known[s]).device
        cuda = dev.startswith("cuda") or (dev == "auto" and cluster_gpus > 0)
        out[s] = gpus_per_scene if cuda else 0.0
    return out


def forget_locked(root: Path, scenes: list[str]) -> list[str]:
    """Drop the scenes' entries from the workspace's dvc.lock, so that DVC looks every stage up in the run-cache
    by its command, deps and params. Kept, an entry whose deps still match makes DVC pull that entry's recorded
    outputs and, when the remote lacks them (a lock committed from a run nobody pushed), run the stage again
    rather than restore the tasks' run. Returns the entries dropped; the restore writes them anew."""
    import yaml

    lock = root / "dvc.lock"
    if not lock.is_file():
        return []
    doc = yaml.safe_load(lock.read_text()) or {}
    stages = doc.get("stages") or {}
    drop = [k for k in stages if k.rpartition("@")[2] in scenes]
    for k in drop:
        del stages[k]
    tmp = lock.with_name(f".dvc.lock.tmp-{os.getpid()}")
    tmp.write_text(yaml.safe_dump(doc, sort_keys=False))
    os.replace(tmp, lock)
    return drop


def restore_workspace(root: Path, scenes: list[str], remote: str) -> tuple[list[str], list[str], int, list[str]]:
    """`dvc repro --pull metrics@S...` in the workspace (after `forget_locked`), with `remote` as the default
    remote for this one call (DVC pulls only from the default remote, and only its Python API, `Repo(config=...)`,
    overrides config per call). Every stage is expected to come back from the run-cache. Returns (ran, restored,
    returncode, lines)."""
    import logging

    from dvc.repo import Repo

    class Lines(logging.Handler):
        def __init__(self):
            super().__init__(logging.INFO)
            self.lines: list[str] = []

        def emit(self, record):
            self.lines.extend(record.getMessage().splitlines())

    log, h = logging.getLogger("dvc"), Lines()
    old_level, old_path = log.level, os.environ.get("PATH", "")
    log.addHandler(h)
    log.setLevel(logging.INFO)
    os.environ["PATH"] = _env()["PATH"]  # a stage that does run finds this interpreter's opengaff
    rc, cwd = 0, os.getcwd()
    os.chdir(root)
    try:
        forget_locked(root, scenes)
        with Repo(str(root), config={"core": {"remote": remote}}) as repo:
            repo.reproduce([f"metrics@{s}" for s in scenes], pull=True)
    except Exception as e:  # noqa: BLE001 - reported with the log tail
        h.lines.append(f"ERROR: {e}")
        rc = 1
    finally:
        log.removeHandler(h)
        log.setLevel(old_level)
        os.environ["PATH"] = old_path
        os.chdir(cwd)
    ran = [m.group(1) for ln in h.lines if (m := _RAN.match(ln))]
    restored = [m.group(1) for ln in h.lines if (m := _RESTORED.match(ln))]
    return ran, restored, rc, h.lines


@dataclass
class BatchReport:
    results: dict[str, SceneResult]
    workspace_ran: list[str] = field(default_factory=list)
    workspace_restored: list[str] = field(default_factory=list)
    workspace_ok: bool = True

    @property
    def ok(self) -> bool:
        return self.workspace_ok and all(r.ok for r in self.results.values())


def run_batch(root: Path, scenes: list[str] | None = None, address: str = "auto", gpus_per_scene: float = 1.0,
              remote: str | None = None, git_url: str | None = None, num_cpus: int | None = None,
              echo=print) -> BatchReport:
    """Every scene as one Ray task, then the workspace restored from the run-cache. See the module docstring."""
    ray = _ray()
    root = Path(root).resolve()
    top, commit = check_workspace(root)
    name, conf = remote_config(top, remote)
    scene_gpus(top, scenes, gpus_per_scene, 0)  # reject unknown scenes before starting Ray
    init = dict(address=address, include_dashboard=False, log_to_driver=True, logging_level="warning")
    if address == "local" and num_cpus is not None:
        init["num_cpus"] = num_cpus
    try:
        ray.init(**init)
    except ConnectionError as e:
        raise BatchError(f"--address {address}: no Ray cluster there ({str(e).splitlines()[0]}); start one with "
                         "`ray start --head` or pass --address local") from None
    try:
        have = ray.cluster_resources().get("GPU", 0)
        gpus = scene_gpus(top, scenes, gpus_per_scene, have)
        if max(gpus.values(), default=0) > have:  # Ray would wait for such a task forever
            s = max(gpus, key=gpus.get)
            raise BatchError(f"params.yaml: base.device of scene {s!r} is CUDA but the Ray cluster has {have:g} GPU(s) "
                             f"for --gpus-per-scene {gpus[s]:g}")
        echo(f"batch: {len(gpus)} scene(s) of commit {commit[:12]} on Ray "
             f"({ray.cluster_resources().get('CPU', 0):.0f} CPU, {ray.cluster_resources().get('GPU', 0):.0f} GPU), "
             f"remote {name!r}")
        remote_task = ray.remote(_ray_task)
        refs = {}
        for s, g in gpus.items():
            t = SceneTask(s, git_url or str(top), commit, name, conf)
            refs[remote_task.options(num_cpus=1, num_gpus=g, name=f"opengaff-batch:{s}").remote(t)] = s
        results: dict[str, SceneResult] = {}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            s = refs[done[0]]
            try:
                res = ray.get(done[0])
            except ray.exceptions.RayError as e:  # the worker or its node died: Ray's retries are used up
                res = SceneResult(s, ok=False, message=str(e).strip().splitlines()[0],
                                  tail=str(e).strip().splitlines()[-TAIL_LINES:])
            results[s] = res
            echo(f"[{len(results)}/{len(refs)}] {res.summary()}")
            for ln in res.tail if not res.ok else []:
                echo(f"    | {ln}")
    finally:
        ray.shutdown()
    report = BatchReport(results)
    good = [s for s, r in results.items() if r.ok]
    if good:
        ran, restored, rc, lines = restore_workspace(top, good, name)
        report.workspace_ran, report.workspace_restored, report.workspace_ok = ran, restored, rc == 0
        echo(f"workspace: {len(restored)} stage(s) restored from the run-cache, {len(ran)} run"
             + (f" ({', '.join(ran)}: not in the run-cache; DVC keeps none for a stage with an uncached output "
                f"that is neither a metric nor a plot, else the workspace differs from commit {commit[:12]})"
                if ran else ""))
        if rc != 0:
            echo(f"workspace: dvc repro --pull failed ({rc}):")
            for ln in lines[-TAIL_LINES:]:
                echo(f"    | {ln}")
    bad = [s for s, r in results.items() if not r.ok]
    echo(f"batch: {len(good)} of {len(results)} scene(s) done" + (f"; failed: {', '.join(bad)}" if bad else ""))
    return report


def _ray_task(task: SceneTask) -> SceneResult:
    """The Ray task: progress lines go to the worker's stdout, which Ray forwards to the driver."""
    return run_scene(task, echo=lambda m: print(m, flush=True))
