"""SIGKILL at several points: a store is either absent or the complete previous one (never torn, and a temporary
sibling is never taken for it); rerunning finishes with the same bytes as an uninterrupted run; long stages
(segment, embed, stage1, stage2) killed around 60% resume instead of starting from zero.

Two kinds of kill: from outside (the test polls the file system and sends SIGKILL, as `kill -9` or the OOM killer
would), and from inside at an exact point (tests/reliability/conftest.py FAULTY: the process SIGKILLs itself right
after the N-th checkpoint, field write or rename), so every window of the commit protocol is hit for sure.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess

import pytest
import torch

from pipeline.core.errors import StoreError
from pipeline.core.schemas import MASKS, VIEWS
from pipeline.core.store import open_store
from tests.reliability.conftest import (
    BIN,
    SCENE,
    assert_same,
    cli,
    env,
    hash_tree,
    leftovers,
    ok,
    output_of,
    sigkill,
    snapshot,
    start,
    wait_for,
)

KILLED = -9


def _art(root):
    return root / "data" / "artifacts" / SCENE


def _ckpt(root, stage):
    return root / "data" / "checkpoints" / SCENE / stage


# ------------------------------------------------------------------------------------------ store commit windows

@pytest.fixture(scope="module")
def views2(reference, tmp_path_factory) -> dict[str, str]:
    """views.zarr of an uninterrupted `import --profile holdout2` (another split: other bytes than the reference's)."""
    root = reference.clone(tmp_path_factory.mktemp("views2"))
    ok(cli(root, "import", SCENE, "--profile", "holdout2"))
    h = hash_tree(_art(root) / "views.zarr")
    assert h != reference.snap["store:views"]
    return h


# fault -> what the store's path holds right after the kill
WINDOWS = [
    ("store_write:2", "previous"),  # two fields written into the temporary store: a torn temporary
    ("commit:1", "previous"),  # every field written, not yet validated or renamed
    ("store_replace:1", "absent"),  # previous store moved aside, the new one not yet in place
    ("store_replace:2", "new"),  # new store in place, the previous one not yet deleted
]


@pytest.mark.slow
@pytest.mark.parametrize("fault,expect", WINDOWS, ids=[w[0] for w in WINDOWS])
def test_kill_inside_store_commit(reference, views2, faulty, tmp_path, fault, expect):
    """`import --profile holdout2` over the reference's views.zarr, SIGKILLed inside each window of the commit."""
    root = reference.clone(tmp_path / "root")
    path = _art(root) / "views.zarr"
    prev = hash_tree(path)
    p = start(root, "import", SCENE, "--profile", "holdout2", wrapper=faulty, fault=fault)
    p.wait(timeout=300)
    out = output_of(p)
    assert p.returncode == KILLED, out[-2000:]
    left = leftovers(_art(root))
    assert left, "the kill left no temporary: it did not happen mid-write"
    if expect == "absent":
        assert not path.exists()
        with pytest.raises(StoreError, match="store not found"):
            open_store(path, VIEWS)
        r = cli(root, "segment", SCENE)  # a reader sees no store (one line), neither the temporary nor the old one
        assert r.returncode == 1 and "views.zarr: store not found" in r.stderr and "Traceback" not in r.stderr
    else:
        assert hash_tree(path) == (prev if expect == "previous" else views2)
        open_store(path, VIEWS)  # complete and valid
    for name in left:  # a temporary is never a valid store under the store's name
        assert name.startswith(".views.zarr.")
        if ".tmp-" in name and fault == "store_write:2":
            with pytest.raises(StoreError):
                open_store(_art(root) / name, VIEWS)
    # rerun: finishes, the same bytes as an uninterrupted run, no temporaries left
    ok(cli(root, "import", SCENE, "--profile", "holdout2"))
    assert hash_tree(path) == views2
    assert not leftovers(_art(root))


def test_sigkill_while_segment_store_is_open(reference, tmp_path):
    """Kill `segment` from outside as soon as its temporary store appears: the previous masks.zarr is untouched
    and valid, the torn temporary is not a store; the rerun resumes and ends byte-identical."""
    root = reference.clone(tmp_path / "root")
    art = _art(root)
    prev = hash_tree(art / "masks.zarr")
    p = start(root, "segment", SCENE)
    caught = wait_for(lambda: any(n.startswith(".masks.zarr.tmp-") for n in os.listdir(art)), p)
    sigkill(p)
    output_of(p)
    assert caught and p.returncode == KILLED, "segment finished before it could be killed"
    tmp = [n for n in leftovers(art) if n.startswith(".masks.zarr.tmp-")]
    assert tmp
    assert hash_tree(art / "masks.zarr") == prev
    open_store(art / "masks.zarr", MASKS)
    with pytest.raises(StoreError):
        open_store(art / tmp[0], MASKS)
    r = ok(cli(root, "segment", SCENE))
    assert snapshot(root)["store:masks"] == reference.snap["store:masks"]
    assert not leftovers(art)
    done = re.search(r"\((\d+) views segmented now, (\d+) from checkpoints\)", r.stderr)
    assert done and int(done.group(1)) + int(done.group(2)) == 8, r.stderr


# ------------------------------------------------------------------------------------------ resume at ~60%

@pytest.mark.slow
def test_stage1_killed_at_60_percent_resumes(reference, tmp_path):
    """SIGKILL from outside once the checkpoint of iteration 18 of 30 is on disk; the rerun starts from there (not
    from zero), and the store, PLY, curves and metrics equal the uninterrupted run's bytes."""
    root = reference.clone(tmp_path / "root")
    ck = _ckpt(root, "stage1") / "stage1_ckpt.pt"
    last = {"id": None, "step": 0}

    def checkpoint_at_60_percent() -> bool:
        try:
            st = os.stat(ck)
        except FileNotFoundError:
            return False
        if (st.st_ino, st.st_mtime_ns, st.st_size) != last["id"]:  # a new checkpoint was renamed into place
            last["id"] = (st.st_ino, st.st_mtime_ns, st.st_size)
            try:
                last["step"] = int(torch.load(ck, map_location="cpu", weights_only=True)["step"])
            except FileNotFoundError:
                return False
        return last["step"] >= 18

    p = start(root, "stage1", SCENE)
    caught = wait_for(checkpoint_at_60_percent, p, poll=0.01)
    sigkill(p)
    out = output_of(p)
    assert caught and p.returncode == KILLED, out[-2000:]
    assert snapshot(root)["store:stage1"] == reference.snap["store:stage1"]  # the previous store, untouched
    r = ok(cli(root, "stage1", SCENE))
    m = re.search(r"stage1: resuming from .* at iteration (\d+)/(\d+)", r.stderr)
    assert m, r.stderr
    start_at, total = int(m.group(1)), int(m.group(2))
    assert total == 30 and last["step"] <= start_at < 30 and start_at % 6 == 0  # >= 18 done: not from zero
    assert_same(reference.snap, snapshot(root), ("store:stage1", "stage1.ply", "plots", "metrics:tiny.stage1.json"))
    assert not _ckpt(root, "stage1").exists()
    assert not leftovers(_art(root))


@pytest.mark.slow
def test_stage2_killed_at_60_percent_resumes(reference, faulty, tmp_path):
    """3 levels x 30 iterations, a checkpoint every 10: killed right after the 5th (level m at 20: 50 of 90
    iterations done); the rerun trains 40, resumes s at 30 and m at 20, and ends byte-identical."""
    root = reference.clone(tmp_path / "root")
    p = start(root, "stage2", SCENE, wrapper=faulty, fault="stage2_ckpt:5")
    p.wait(timeout=300)
    out = output_of(p)
    assert p.returncode == KILLED, out[-2000:]
    assert sorted(os.listdir(_ckpt(root, "stage2"))) == ["stage2_m.pt", "stage2_s.pt"]
    assert snapshot(root)["store:stage2"] == reference.snap["store:stage2"]
    r = ok(cli(root, "stage2", SCENE))
    resumed = dict(re.findall(r"\[stage2:(\w+)\] resumed from .* at iteration (\d+)", r.stderr))
    assert resumed == {"s": "30", "m": "20"}, r.stderr
    assert_same(reference.snap, snapshot(root), ("store:stage2", "plots"))
    assert not _ckpt(root, "stage2").exists()


PER_VIEW = [("segment", "masks", r"\((\d+) views segmented now, (\d+) from checkpoints\)"),
            ("embed", "features", r"\((\d+) views embedded now\)")]


@pytest.mark.parametrize("stage,store,now", PER_VIEW, ids=[p[0] for p in PER_VIEW])
def test_per_view_stage_killed_at_60_percent_resumes(reference, faulty, tmp_path, stage, store, now):
    """Killed right after the 5th of 8 per-view checkpoints: the rerun does 3 views, not 8, byte-identical."""
    root = reference.clone(tmp_path / "root")
    p = start(root, stage, SCENE, wrapper=faulty, fault="item_save:5")
    p.wait(timeout=300)
    out = output_of(p)
    assert p.returncode == KILLED, out[-2000:]
    assert len(list(_ckpt(root, stage).glob("*.npz"))) == 5
    assert snapshot(root)[f"store:{store}"] == reference.snap[f"store:{store}"]
    r = ok(cli(root, stage, SCENE))
    assert f"[{stage}] resuming: 5/8 views already done" in r.stderr, r.stderr
    m = re.search(now, r.stderr)
    assert m and int(m.group(1)) == 3, r.stderr
    assert snapshot(root)[f"store:{store}"] == reference.snap[f"store:{store}"]
    assert not _ckpt(root, stage).exists()


# ------------------------------------------------------------------------------------------ under dvc repro

@pytest.mark.slow
def test_dvc_repro_after_sigkill_finishes_with_the_same_bytes(graphs, tmp_path):
    """`dvc repro -f stage1@SCENE` SIGKILLed (dvc and its child, as if the job was killed) once stage 1 is 60%
    done. Retyping the command resumes stage 1 from its checkpoint; `dvc repro` then finds nothing to do
    (stage 1's outputs came out identical), the bytes equal the uninterrupted run's and `dvc status` is clean.
    (A plain `dvc repro` right after the kill would instead check the earlier outputs out of the DVC cache.)"""
    ws = graphs.workspace
    assert ws.returncodes[SCENE] == 0, ws.outputs[SCENE][-3000:]
    root = tmp_path / "ws"
    shutil.copytree(ws.root, root, symlinks=True)
    ck = _ckpt(root, "stage1") / "stage1_ckpt.pt"

    def sixty_percent() -> bool:
        try:
            return int(torch.load(ck, map_location="cpu", weights_only=True)["step"]) >= 18
        except (FileNotFoundError, RuntimeError, EOFError):
            return False

    p = subprocess.Popen([str(BIN / "dvc"), "repro", "-f", f"stage1@{SCENE}"], cwd=root, env=env(),
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    caught = wait_for(sixty_percent, p, poll=0.05)
    os.killpg(p.pid, signal.SIGKILL)
    out = p.communicate(timeout=60)[0]
    assert caught and p.returncode == KILLED, out[-2000:]
    store = _art(root) / "stage1.zarr"
    assert not store.exists() or hash_tree(store) == graphs.reference.snap["store:stage1"]  # absent or previous
    dvc = lambda *a: subprocess.run([str(BIN / "dvc"), *a], cwd=root, env=env(), capture_output=True,  # noqa: E731
                                    text=True, timeout=600)
    r = dvc("repro", "-f", f"stage1@{SCENE}")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    m = re.search(r"stage1: resuming from .* at iteration (\d+)/30", r.stdout + r.stderr)
    assert m and int(m.group(1)) >= 18, (r.stdout + r.stderr)[-3000:]
    r = dvc("repro", f"metrics@{SCENE}")
    assert r.returncode == 0 and "Running stage" not in r.stdout, r.stdout[-3000:] + r.stderr[-3000:]
    assert_same(graphs.reference.snap, snapshot(root, SCENE))
    st = dvc("status", "--json")
    assert st.returncode == 0 and st.stdout.strip() in ("", "{}"), st.stdout + st.stderr


# ------------------------------------------------------------------------------------------ metrics pictures

@pytest.mark.parametrize("n", [1, 2], ids=["after_picture_1", "after_picture_2"])
def test_metrics_killed_at_each_picture_keeps_the_old_pictures(reference, faulty, tmp_path, n):
    """`metrics` SIGKILLed right after its n-th of 2 eval pictures: pictures/ still holds every old picture (the
    new ones are built in a temporary sibling), the metrics JSON and CSV are whole; the rerun cleans up and
    ends byte-identical."""
    root = reference.clone(tmp_path / "root")
    assert len([k for k in reference.snap["pictures"] if k.endswith(".png")]) == 2
    p = start(root, "metrics", SCENE, wrapper=faulty, fault=f"picture:{n}")
    p.wait(timeout=300)
    out = output_of(p)
    assert p.returncode == KILLED, out[-2000:]
    snap = snapshot(root)
    assert snap["pictures"] == reference.snap["pictures"], "the old pictures were not kept whole"
    assert_same(reference.snap, snap, ("plots", "metrics:tiny.json"))
    assert any(n.startswith(".pictures.tmp-") for n in leftovers(_art(root)))
    ok(cli(root, "metrics", SCENE))
    assert_same(reference.snap, snapshot(root), ("pictures", "plots", "metrics:tiny.json"))
    assert not leftovers(_art(root))
