"""pipeline.train.checkpoint: the one checkpoint file format of stage 1 and stage 2."""

from __future__ import annotations

import pickle

import pytest
import torch

from pipeline.core.errors import OutputError
from pipeline.train.checkpoint import load_checkpoint, save_checkpoint


def test_round_trip_under_its_key(tmp_path):
    path = tmp_path / "deep" / "run.pt"  # the folder is made
    state = {"step": 7, "w": torch.arange(4.0), "curves": [{"loss": 0.5}]}
    save_checkpoint(path, "k1", state, "test checkpoint")
    ck = load_checkpoint(path, "k1", "[t]")
    assert ck["key"] == "k1" and ck["step"] == 7 and ck["curves"] == [{"loss": 0.5}]
    torch.testing.assert_close(ck["w"], torch.arange(4.0))
    assert [p.name for p in path.parent.iterdir()] == ["run.pt"]  # no temporary left beside it


def test_missing_file_is_none_and_silent(tmp_path, capsys):
    assert load_checkpoint(tmp_path / "none.pt", "k", "[t]") is None
    assert capsys.readouterr().err == ""


def test_other_key_is_named_and_ignored(tmp_path, capsys):
    path = tmp_path / "run.pt"
    save_checkpoint(path, "old", {"step": 1}, "test checkpoint")
    assert load_checkpoint(path, "new", "[t]") is None
    assert f"[t] {path}: made with other settings or data; starting fresh" in capsys.readouterr().err


@pytest.mark.parametrize("content", [b"", b"not a checkpoint", "list"])
def test_unreadable_file_is_named_and_ignored(tmp_path, capsys, content):
    path = tmp_path / "run.pt"
    if content == "list":  # a valid torch file, but not a checkpoint dict
        torch.save([1, 2], path)
    else:
        path.write_bytes(content)
    assert load_checkpoint(path, "k", "stage1:") is None
    err = capsys.readouterr().err
    assert f"stage1: {path}: unreadable checkpoint (" in err and "starting fresh" in err


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def test_a_planted_pickle_is_never_run(tmp_path):
    marker = tmp_path / "PWNED"
    path = tmp_path / "run.pt"
    path.write_bytes(pickle.dumps({"key": "k", "x": _Evil(marker)}))
    assert load_checkpoint(path, "k", "[t]") is None
    torch.save({"key": "k", "x": _Evil(marker)}, path)
    assert load_checkpoint(path, "k", "[t]") is None
    assert not marker.exists()


def test_a_failed_write_names_the_checkpoint_and_keeps_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "run.pt"
    save_checkpoint(path, "k", {"step": 1}, "test checkpoint")
    before = path.read_bytes()
    import pipeline.core.atomic as atomic

    def full_disk(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(atomic.os, "replace", full_disk)
    with pytest.raises(OutputError, match="test checkpoint"):
        save_checkpoint(path, "k", {"step": 2}, "test checkpoint")
    monkeypatch.undo()
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["run.pt"]
