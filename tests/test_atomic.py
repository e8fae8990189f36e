"""pipeline.core.atomic: an output is replaced whole or not at all; a failed write leaves no temporary and says why."""

from __future__ import annotations

import os

import numpy as np
import pytest

from pipeline.core.atomic import atomic_dir, atomic_open, write_text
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
