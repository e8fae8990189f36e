"""On CPU the same params and seed give byte-identical outputs for every stage.

The tiny graph runs twice (session fixture `graphs`): once stage by stage with the CLI, once under `dvc repro` in
another root; every file of every store (and the synthetic scene, PLY, plots, pictures, metrics JSON) is compared
byte for byte. Equal bytes across two roots also show that no store records an absolute path; the attributes are
scanned for paths and timestamps as well, so a leak is named even where it would coincide.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from tests.reliability.conftest import SCENE, STORES, assert_same, snapshot

# ISO dates/times, or a float that looks like a Unix time (2001..2286) in seconds
_TIME = re.compile(r"\b(19|20)\d\d-[01]\d-[0-3]\d([T ][0-2]\d:[0-5]\d)?|\b1[0-9]{9}\.\d+\b")


@pytest.mark.slow
def test_second_run_is_byte_identical(graphs):
    reference, ws = graphs.reference, graphs.workspace
    assert ws.returncodes[SCENE] == 0, ws.outputs[SCENE][-3000:]
    snap = snapshot(ws.root, SCENE)
    assert set(snap) == set(reference.snap)
    assert {f"store:{s}" for s in STORES} <= set(snap)
    assert_same(reference.snap, snap)  # every store, scene file, PLY, plot, picture and metrics JSON


def _json_texts(root: Path) -> dict[str, str]:
    art = root / "data" / "artifacts" / SCENE
    out = {str(p.relative_to(root)): p.read_text() for p in sorted(art.rglob("zarr.json"))}
    for p in sorted((root / "data" / "metrics").glob(f"{SCENE}*.json")):
        out[str(p.relative_to(root))] = p.read_text()
    return out


def test_stores_record_no_paths_or_times(reference):
    texts = _json_texts(reference.root)
    assert any(k.endswith("stage1.zarr/zarr.json") for k in texts)
    root = str(reference.root)
    for name, text in texts.items():
        assert root not in text and str(Path(root).resolve()) not in text, f"{name} records the project root"
        assert "/tmp/" not in text and "/home/" not in text, f"{name} records an absolute path"
        m = _TIME.search(text)
        assert m is None, f"{name} records what looks like a time: {m.group(0) if m else ''}"
        json.loads(text)  # and is plain JSON


def test_resolved_params_recorded_in_every_store(reference):
    """Every store says which stage, schema and parameters made it (what makes equal bytes meaningful)."""
    for s in STORES:
        attrs = json.loads((reference.root / "data" / "artifacts" / SCENE / f"{s}.zarr" / "zarr.json").read_text())
        a = attrs["attributes"]
        assert a["schema"] == s and a["schema_version"] >= 1 and a["package_version"], s
        assert a["params"]["base"] == {"seed": 0, "device": "cpu"}, s
