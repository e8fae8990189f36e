"""The CLI turns user mistakes into one line on stderr and a non-zero exit code, never a traceback."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
EXE = Path(sys.executable).parent / "opengaff"


def _run(args, cwd):
    env = dict(os.environ, OPENGAFF_PLAIN_PROGRESS="1")
    return subprocess.run([str(EXE), *args], cwd=cwd, env=env, capture_output=True, text=True)


@pytest.fixture()
def proj(tmp_path):
    doc = yaml.safe_load((ROOT / "params.yaml").read_text())
    doc["scenes"] = {"demo": "demo", "ghost": "paper"}
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(doc))
    return tmp_path


def _one_line_error(r, code, needle):
    assert r.returncode == code, (r.returncode, r.stderr)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert needle in lines[0], lines[0]


def test_help_lists_the_stages(proj):
    r = _run(["--help"], proj)
    assert r.returncode == 0
    for name in ("synth", "import", "segment", "embed", "pca", "codebook", "stage1", "stage2", "query", "metrics", "ask"):
        assert name in r.stdout


def test_usage_errors(proj):
    _one_line_error(_run(["import"], proj), 2, "Missing argument")
    _one_line_error(_run(["import", "demo", "--bogus"], proj), 2, "No such option: --bogus")
    _one_line_error(_run(["import", "nope"], proj), 2, "scenes.nope: scene is not listed")


def test_bad_param_rejected_before_work(proj):
    doc = yaml.safe_load((proj / "params.yaml").read_text())
    doc["stage1"]["field"]["lambda_ld"] = "big"
    (proj / "params.yaml").write_text(yaml.safe_dump(doc))
    r = _run(["stage1", "demo"], proj)
    _one_line_error(r, 2, "stage1.field.lambda_ld: expected a number, got 'big'")
    assert not (proj / "data").exists()  # nothing written


def test_listed_scene_without_folder(proj):
    r = _run(["import", "ghost"], proj)
    _one_line_error(r, 1, "data/scenes/ghost: scene folder not found")
    assert not (proj / "data" / "artifacts").exists()
