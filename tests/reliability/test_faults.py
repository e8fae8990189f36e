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

import pytest

from pipeline.errors import StoreError
from pipeline.schemas import MASKS, PCA
from pipeline.store import open_store
from tests.reliability.conftest import (SCENE, assert_same, cli, hash_tree, leftovers, ok, output_of, sigkill,
                                        snapshot, start, wait_for)

KILLED = -9


def _art(root):
    return root / "data" / "artifacts" / SCENE


def _ckpt(root, stage):
    return root / "data" / "checkpoints" / SCENE / stage


# ------------------------------------------------------------------------------------------ store commit windows

@pytest.fixture(scope="module")
def pca8(reference, tmp_path_factory) -> dict[str, str]:
    """pca.zarr of an uninterrupted `pca --profile tiny8` (d = 8: different bytes from the reference's d = 16)."""
    root = reference.clone(tmp_path_factory.mktemp("pca8"))
    ok(cli(root, "pca", SCENE, "--profile", "tiny8"))
    h = hash_tree(_art(root) / "pca.zarr")
    assert h != reference.snap["store:pca"]
    return h


# fault -> what the path holds right after the kill
WINDOWS = [
    ("store_write:2", "previous"),  # two fields written into the temporary store: torn temporary
    ("commit:1", "previous"),  # every field written, not yet validated or renamed
    ("store_replace:1", "absent"),  # previous store moved aside, the new one not yet in place
    ("store_replace:2", "new"),  # new store in place, the previous one not yet deleted
]


@pytest.mark.slow
@pytest.mark.parametrize("fault,expect", WINDOWS, ids=[w[0] for w in WINDOWS])
def test_kill_inside_store_commit(reference, pca8, faulty, tmp_path, fault, expect):
    root = reference.clone(tmp_path / "root")
    path = _art(root) / "pca.zarr"
    prev = hash_tree(path)
    p = start(root, "pca", SCENE, "--profile", "tiny8", wrapper=faulty, fault=fault)
    p.wait(timeout=300)
    out = output_of(p)
    assert p.returncode == KILLED, out[-2000:]
    left = leftovers(_art(root))
    assert left, "the kill left no temporary: it did not happen mid-write"
    if expect == "absent":
        assert not path.exists()
        with pytest.raises(StoreError, match="store not found"):
            open_store(path, PCA)
        r = cli(root, "stage1", SCENE)  # a reader sees no store (one line), not the temporary or the old one
        assert r.returncode == 1 and "pca.zarr: store not found" in r.stderr and "Traceback" not in r.stderr
    else:
        assert hash_tree(path) == (prev if expect == "previous" else pca8)
        open_store(path, PCA)  # complete and valid
    for name in left:  # a temporary is never a valid store under the store's name
        assert name.startswith(".pca.zarr.")
        if ".tmp-" in name and fault == "store_write:2":
            with pytest.raises(StoreError):
                open_store(_art(root) / name, PCA)
    # rerun: finishes, the same bytes as an uninterrupted run, no temporaries left
    ok(cli(root, "pca", SCENE, "--profile", "tiny8"))
    assert hash_tree(path) == pca8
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
    """SIGKILL from outside once the 3rd checkpoint (iteration 18 of 30) is on disk; the rerun starts at 18, and
    the store, PLY, curves and metrics equal the uninterrupted run's bytes."""
    root = reference.clone(tmp_path / "root")
    ck = _ckpt(root, "stage1") / "stage1_ckpt.pt"
    seen: set[int] = set()

    def third_checkpoint() -> bool:
        try:
            seen.add(os.stat(ck).st_ino)  # each checkpoint is a new file renamed into place
        except FileNotFoundError:
            pass
        return len(seen) >= 3

    p = start(root, "stage1", SCENE)
    caught = wait_for(third_checkpoint, p)
    sigkill(p)
    out = output_of(p)
    assert caught and p.returncode == KILLED, out[-2000:]
    assert snapshot(root)["store:stage1"] == reference.snap["store:stage1"]  # the previous store, untouched
    r = ok(cli(root, "stage1", SCENE))
    m = re.search(r"stage1: resuming from .* at iteration (\d+)/(\d+)", r.stderr)
    assert m, r.stderr
    assert (int(m.group(1)), int(m.group(2))) == (18, 30)  # 12 of 30 iterations run again, not 30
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


@pytest.mark.parametrize("stage,store,now", [("segment", "masks", r"\((\d+) views segmented now, (\d+) from checkpoints\)"),
                                             ("embed", "features", r"\((\d+) views embedded now\)")])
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
