from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import pytest

from pipeline.core.errors import StoreError
from pipeline.core.store import STR, Field, Schema, StoreWriter, open_store, write_store

S = Schema("toy", 1, (
    Field("img", "uint8", ("V", "H", "W", 3)),
    Field("names", STR, ("V",)),
    Field("K", "float32", ("V", 3, 3)),
    Field("extra", "int32", ("P",), optional=True),
), attrs=("scene",))


def _arrays(V=3):
    rng = np.random.default_rng(0)
    return {"img": rng.integers(0, 255, (V, 4, 5, 3), dtype=np.uint8), "names": [f"f{i}" for i in range(V)],
            "K": np.tile(np.eye(3, dtype=np.float32), (V, 1, 1))}


def _digest(p: Path) -> str:
    m = hashlib.md5()
    for f in sorted(p.rglob("*")):
        if f.is_file():
            m.update(str(f.relative_to(p)).encode())
            m.update(f.read_bytes())
    return m.hexdigest()


def test_roundtrip_and_attrs(tmp_path):
    write_store(tmp_path / "a.zarr", S, _arrays(), stage="t", params={"x": 1}, attrs={"scene": "demo"})
    s = open_store(tmp_path / "a.zarr", S)
    assert s.names("names") == ["f0", "f1", "f2"]
    np.testing.assert_array_equal(s["img"], _arrays()["img"])
    a = s.attrs
    assert a["stage"] == "t" and a["schema"] == "toy" and a["schema_version"] == 1 and a["params"] == {"x": 1}
    assert "package_version" in a and a["scene"] == "demo"
    assert "extra" not in s


def test_byte_identical(tmp_path):
    write_store(tmp_path / "a.zarr", S, _arrays(), stage="t", params={}, attrs={"scene": "d"})
    write_store(tmp_path / "b.zarr", S, _arrays(), stage="t", params={}, attrs={"scene": "d"})
    assert _digest(tmp_path / "a.zarr") == _digest(tmp_path / "b.zarr")


def test_few_files_for_large_arrays(tmp_path):
    big = {"img": np.zeros((64, 256, 256, 3), np.uint8), "names": [str(i) for i in range(64)],
           "K": np.zeros((64, 3, 3), np.float32)}
    write_store(tmp_path / "a.zarr", S, big, stage="t", params={}, attrs={"scene": "d"})
    assert len([f for f in (tmp_path / "a.zarr").rglob("*") if f.is_file()]) < 20


def test_failed_write_leaves_previous_store(tmp_path):
    write_store(tmp_path / "a.zarr", S, _arrays(), stage="t", params={"v": 1}, attrs={"scene": "d"})
    before = _digest(tmp_path / "a.zarr")
    with pytest.raises(RuntimeError):
        with StoreWriter(tmp_path / "a.zarr", S, stage="t", params={"v": 2}, attrs={"scene": "d"}) as w:
            w.write("img", _arrays()["img"])
            raise RuntimeError("killed")
    assert _digest(tmp_path / "a.zarr") == before
    assert sorted(os.listdir(tmp_path)) == ["a.zarr"]  # no temporary left behind


def test_incomplete_store_is_never_committed(tmp_path):
    with pytest.raises(StoreError, match="field 'K' is missing"):
        with StoreWriter(tmp_path / "a.zarr", S, stage="t", params={}, attrs={"scene": "d"}) as w:
            w.write("img", _arrays()["img"])
            w.write("names", _arrays()["names"])
    assert not (tmp_path / "a.zarr").exists()
    assert os.listdir(tmp_path) == []


def test_validation_names_store_and_field(tmp_path):
    arr = _arrays()
    arr["K"] = np.zeros((2, 3, 3), np.float32)  # V mismatch
    with pytest.raises(StoreError, match=r"field 'K' axis 0 \(V\) is 2, but V = 3"):
        write_store(tmp_path / "a.zarr", S, arr, stage="t", params={}, attrs={"scene": "d"})
    arr = _arrays()
    arr["K"] = arr["K"].astype(np.float64)
    with pytest.raises(StoreError, match="field 'K' has dtype float64, expected float32"):
        write_store(tmp_path / "a.zarr", S, arr, stage="t", params={}, attrs={"scene": "d"})
    write_store(tmp_path / "a.zarr", S, _arrays(), stage="t", params={}, attrs={"scene": "d"})
    other = Schema("toy", 2, S.fields)
    with pytest.raises(StoreError, match=r"a\.zarr: attribute 'schema_version' is 1, expected 2"):
        open_store(tmp_path / "a.zarr", other)
    wrong = Schema("toy", 1, (Field("img", "uint8", ("V", "H", "W", 4)),) + S.fields[1:])
    with pytest.raises(StoreError, match="field 'img' axis 3 is 3, expected 4"):
        open_store(tmp_path / "a.zarr", wrong)
    with pytest.raises(StoreError, match="store not found"):
        open_store(tmp_path / "missing.zarr", S)


def test_stale_temporaries_are_cleaned(tmp_path):
    (tmp_path / ".a.zarr.tmp-99999").mkdir()
    write_store(tmp_path / "a.zarr", S, _arrays(), stage="t", params={}, attrs={"scene": "d"})
    assert sorted(os.listdir(tmp_path)) == ["a.zarr"]
