"""Several scenes on one machine: two `dvc repro metrics@SCENE` processes in one workspace, at the same time (the
supported way the README documents), give the same bytes as processing each scene alone with the CLI, and leave
a dvc.lock that knows both (`dvc status` clean afterwards).

The runs happen in the session fixture `graphs` (conftest.py), side by side with the sequential baselines.
"""

from __future__ import annotations

import json
import subprocess

import pytest
import yaml

from tests.reliability.conftest import BIN, OTHER, SCENE, assert_same, env, snapshot


@pytest.mark.slow
def test_two_scenes_in_parallel_equal_sequential(graphs):
    ws = graphs.workspace
    for sc in (SCENE, OTHER):
        assert ws.returncodes[sc] == 0, f"dvc repro metrics@{sc}:\n{ws.outputs[sc][-3000:]}"
        for stage in ("synth", "import", "segment", "embed", "pca", "codebook", "stage1", "stage2", "query", "metrics"):
            assert f"Running stage '{stage}@{sc}'" in ws.outputs[sc], ws.outputs[sc][-3000:]
    # each scene equals its run alone: the scene, every store, PLY, plots, pictures, metrics JSON
    assert_same(graphs.reference.snap, snapshot(ws.root, SCENE))
    assert_same(graphs.other.snap, snapshot(ws.root, OTHER))
    assert graphs.reference.snap["store:stage1"] != graphs.other.snap["store:stage1"]  # really two scenes


@pytest.mark.slow
def test_dvc_lock_records_both_scenes(graphs):
    ws = graphs.workspace
    assert all(rc == 0 for rc in ws.returncodes.values()), ws.outputs
    st = subprocess.run([str(BIN / "dvc"), "status", "--json"], cwd=ws.root, env=env(), capture_output=True,
                        text=True, timeout=300)
    assert st.returncode == 0 and json.loads(st.stdout.strip() or "{}") == {}, st.stdout + st.stderr
    lock = yaml.safe_load((ws.root / "dvc.lock").read_text())["stages"]
    want = {f"{stage}@{sc}" for stage in ("import", "stage1", "stage2", "metrics") for sc in (SCENE, OTHER)}
    assert want <= set(lock), sorted(want - set(lock))


def test_two_writers_of_one_store_both_finish(reference, faulty, tmp_path):
    """The same stage of the same scene started twice (a user's second terminal, a retried job): the writer that
    starts second must not delete the first one's live temporary store. Both finish, the store is complete."""
    import time

    from tests.reliability.conftest import cli, hash_tree, leftovers, output_of, start

    root = reference.clone(tmp_path / "root")
    art = root / "data" / "artifacts" / SCENE
    first = start(root, "import", SCENE, wrapper=faulty, fault="stall_write:3")  # paused after 3 fields
    t0 = time.monotonic()
    while not (root / ".stalled").exists():
        assert first.poll() is None and time.monotonic() - t0 < 120, output_of(first)
        time.sleep(0.02)
    second = cli(root, "import", SCENE)  # runs start to finish while the first is paused mid-write
    (root / ".go").touch()
    first.wait(timeout=120)
    out = output_of(first)
    assert second.returncode == 0, second.stderr[-2000:]
    assert first.returncode == 0, out[-2000:]
    assert hash_tree(art / "views.zarr") == reference.snap["store:views"]
    assert not leftovers(art)
