"""pipeline.core.atomic: an output is replaced whole or not at all; a failed write leaves no temporary and says why."""

from __future__ import annotations

import errno
import os

import numpy as np
import pytest

from pipeline.core.atomic import atomic_dir, atomic_open, write_csv, write_text
from pipeline.core.errors import OutputError, StoreError
from pipeline.core.store import Field, Schema, open_store, write_store


def test_failed_file_write_keeps_the_old_file_and_no_temporary(tmp_path):
    out = tmp_path / "queries.csv"
    write_text(out, "old\n")
    with pytest.raises(RuntimeError):
        with atomic_open(out) as f:
            f.write("half of the new")
            raise RuntimeError("killed mid-write")
    assert out.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["queries.csv"]


def test_failed_folder_write_keeps_the_old_folder(tmp_path):
    pics = tmp_path / "pictures"
    with atomic_dir(pics) as d:
        (d / "a.png").write_bytes(b"A")
        (d / "b.png").write_bytes(b"B")
    with pytest.raises(RuntimeError):
        with atomic_dir(pics) as d:
            (d / "a.png").write_bytes(b"new A")
            raise RuntimeError("killed after one picture")
    assert {p.name: p.read_bytes() for p in pics.iterdir()} == {"a.png": b"A", "b.png": b"B"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pictures"]


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_disk_full_is_one_error_naming_the_path(tmp_path):
    out = tmp_path / "x.json"
    with pytest.raises(OutputError, match=r"x\.json: cannot write \(no space left on device\)"):
        with atomic_open(out, "wb") as f:
            f.close()
            f = open("/dev/full", "wb")  # the temporary exists; its bytes hit a full device
            f.write(b"0" * 65536)
            f.flush()
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("kind", ["file", "folder"])
def test_a_file_system_error_in_the_block_is_one_error_and_no_temporary(tmp_path, kind):
    out = tmp_path / "pictures"
    with pytest.raises(OutputError, match=r"pictures: cannot write \(no space left on device\)$"):
        with (atomic_open(out) if kind == "file" else atomic_dir(out)):
            raise OSError(errno.ENOSPC, "No space left on device")
    assert not list(tmp_path.iterdir())


def test_write_csv_bytes(tmp_path):
    """What the stages' plots have always been (dvc.lock hashes them): csv's excel dialect, CRLF, UTF-8."""
    out = tmp_path / "plots" / "t.csv"
    write_csv(out, ("k", "name", "value"), [[3, "a,b", 0.25], [4, "café", None], (5, 'say "hi"', f"{1 / 3:.6f}")])
    assert out.read_bytes() == ('k,name,value\r\n3,"a,b",0.25\r\n4,café,\r\n5,"say ""hi""",0.333333\r\n'
                                .encode("utf-8"))
    assert sorted(p.name for p in out.parent.iterdir()) == ["t.csv"]


def test_write_csv_failing_row_keeps_the_old_file(tmp_path):
    out = tmp_path / "t.csv"
    write_text(out, "old\n")

    def rows():
        yield [1, 2]
        raise RuntimeError("a bug while making the rows")

    with pytest.raises(RuntimeError):
        write_csv(out, ["a", "b"], rows())
    assert out.read_text() == "old\n" and sorted(p.name for p in tmp_path.iterdir()) == ["t.csv"]


def test_store_content_hash_follows_the_chunks(tmp_path):
    schema = Schema("t", 1, (Field("a", "float32", ("N",)),))
    write_store(tmp_path / "a.zarr", schema, {"a": np.arange(5, dtype=np.float32)}, stage="t", params={})
    write_store(tmp_path / "b.zarr", schema, {"a": np.arange(5, dtype=np.float32)}, stage="t", params={})
    write_store(tmp_path / "c.zarr", schema, {"a": np.arange(5, dtype=np.float32) + 1}, stage="t", params={})
    h = {k: open_store(tmp_path / f"{k}.zarr", schema).content_hash() for k in "abc"}
    assert h["a"] == h["b"] != h["c"]
    chunk = tmp_path / "c.zarr" / "a" / "c" / "0"
    chunk.write_bytes(chunk.read_bytes()[:-1] + bytes([chunk.read_bytes()[-1] ^ 1]))  # one bit flipped
    with pytest.raises(StoreError, match=r"c\.zarr: array 'a', chunk 0 is corrupt"):
        open_store(tmp_path / "c.zarr", schema)["a"]
