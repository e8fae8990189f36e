"""Changing one stage's parameter makes exactly that stage and its descendants stale (`dvc status`)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _env():
    env = dict(os.environ, DVC_NO_ANALYTICS="1", OPENGAFF_PLAIN_PROGRESS="1")
    env["PATH"] = f"{BIN}{os.pathsep}{env.get('PATH', '')}"
    return env


def _dvc(cwd: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / "dvc"), *args], cwd=cwd, env=_env(), capture_output=True, text=True)


def _stale(cwd: Path) -> set[str]:
    r = _dvc(cwd, "status", "--json")
    assert r.returncode == 0, r.stderr
    return set(json.loads(r.stdout or "{}"))


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Path:
    """A copy of the project with an up-to-date demo graph (CI ran `dvc repro` before the tests)."""
    dst = tmp_path_factory.mktemp("ws") / "repo"
    skip = {ROOT / ".venv", ROOT / ".dvc-site-cache", ROOT / ".dvc" / "tmp", ROOT / "data" / "checkpoints",
            ROOT / "bench" / "out"}  # the DVC cache comes along: without it every output would look changed
    shutil.copytree(ROOT, dst, symlinks=True, ignore=lambda d, names: [
        n for n in names if Path(d) / n in skip or n in ("__pycache__", ".pytest_cache")])
    if _stale(dst):
        r = _dvc(dst, "repro")
        assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert _stale(dst) == set()
    return dst


def _edit(ws: Path, path: list[str], value) -> None:
    p = ws / "params.yaml"
    doc = yaml.safe_load(p.read_text())
    d = doc
    for k in path[:-1]:
        d = d.setdefault(k, {}) if d.get(k) is not None else d.__setitem__(k, {}) or d[k]
    d[path[-1]] = value
    p.write_text(yaml.safe_dump(doc, sort_keys=False))


def _ran(out: str) -> set[str]:
    return {line.split("'")[1] for line in out.splitlines() if line.startswith("Running stage '")}


@pytest.mark.slow
def test_param_change_reruns_only_descendants(workspace):
    """DVC lists the stage whose declared params changed; `dvc repro` then runs it and exactly its descendants."""
    orig = (workspace / "params.yaml").read_text()
    scenes = yaml.safe_load(orig)["scenes"]
    demo = sorted(s for s, prof in scenes.items() if prof == "demo")  # every scene of the edited profile
    assert "demo" in demo and len(demo) >= 2
    try:
        _edit(workspace, ["profiles", "demo", "stage2", "lambda_entropy"], 0.01)
        assert _stale(workspace) == {f"stage2@{s}" for s in demo}
        r = _dvc(workspace, "repro", "--no-run-cache", "metrics@demo")  # one scene's chain is enough to see it
        assert r.returncode == 0, r.stderr[-2000:]
        assert _ran(r.stdout) == {"stage2@demo", "query@demo", "metrics@demo"}
        assert _stale(workspace) == {f"stage2@{s}" for s in demo if s != "demo"}
        (workspace / "params.yaml").write_text(orig)
        r = _dvc(workspace, "repro")  # back to the original value: restored from the run-cache
        assert r.returncode == 0 and _stale(workspace) == set(), r.stderr[-2000:]
        _edit(workspace, ["profiles", "demo", "pca", "dim"], 8)
        assert _stale(workspace) == {f"pca@{s}" for s in demo}
        (workspace / "params.yaml").write_text(orig)
        _edit(workspace, ["stage1", "field", "lambda_ld"], 0.02)  # a paper default both demo profiles inherit
        assert _stale(workspace) == {f"stage1@{s}" for s in scenes}
        (workspace / "params.yaml").write_text(orig)
        _edit(workspace, ["profiles", "paper", "stage1", "schedule", "iterations"], 100)  # another profile: demo unaffected
        assert _stale(workspace) == set()
        (workspace / "params.yaml").write_text(orig)
        _edit(workspace, ["metrics", "protocol"], "langsplatv2")
        assert _stale(workspace) == {f"metrics@{s}" for s in scenes}
    finally:
        (workspace / "params.yaml").write_text(orig)
