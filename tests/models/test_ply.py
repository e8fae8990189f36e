from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.errors import InputError
from pipeline.scene.ply import read_gaussian_ply, read_ply, write_gaussian_ply, write_point_ply


def _header(path) -> list[str]:
    data = open(path, "rb").read()
    return data[: data.index(b"end_header\n")].decode().splitlines()


def test_gaussian_ply_layout_is_3dgs_and_round_trips(tmp_path):
    rng = np.random.default_rng(0)
    n, k = 7, 16
    g = {"means": rng.normal(size=(n, 3)), "quats": rng.normal(size=(n, 4)), "scales": rng.normal(size=(n, 3)),
         "opacities": rng.normal(size=n), "sh0": rng.normal(size=(n, 1, 3)), "shN": rng.normal(size=(n, k - 1, 3))}
    g = {key: v.astype(np.float32) for key, v in g.items()}
    path = tmp_path / "splat.ply"
    write_gaussian_ply(path, **g)
    hdr = _header(path)
    assert hdr[:3] == ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    names = [line.split()[2] for line in hdr if line.startswith("property")]
    expected = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
                + [f"f_rest_{i}" for i in range(45)] + ["opacity", "scale_0", "scale_1", "scale_2"]
                + ["rot_0", "rot_1", "rot_2", "rot_3"])
    assert names == expected
    assert all(line.split()[1] == "float" for line in hdr if line.startswith("property"))
    assert path.stat().st_size == len("\n".join(hdr)) + len("\nend_header\n") + n * len(expected) * 4
    raw = read_ply(path)
    # channel-major f_rest: the first K-1 entries are the red coefficients
    np.testing.assert_array_equal(np.stack([raw[f"f_rest_{i}"] for i in range(15)], 1), g["shN"][:, :, 0])
    np.testing.assert_array_equal(raw["f_rest_15"], g["shN"][:, 0, 1])
    back = read_gaussian_ply(path)
    for key, v in g.items():
        np.testing.assert_array_equal(back[key], v)
    assert not (tmp_path / "splat.ply.tmp").exists()


def test_gaussian_ply_degree_zero(tmp_path):
    n = 3
    write_gaussian_ply(tmp_path / "a.ply", np.zeros((n, 3)), np.tile([1.0, 0, 0, 0], (n, 1)), np.zeros((n, 3)),
                       np.zeros(n), np.ones((n, 1, 3)), np.zeros((n, 0, 3)))
    back = read_gaussian_ply(tmp_path / "a.ply")
    assert back["shN"].shape == (n, 0, 3) and back["sh0"].shape == (n, 1, 3)


def test_point_ply_with_extra_int_props(tmp_path):
    xyz = np.arange(12, dtype=np.float32).reshape(4, 3)
    rgb = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [9, 9, 9]], np.uint8)
    label = np.array([3, -1, 0, 70000], np.int64)
    write_point_ply(tmp_path / "p.ply", xyz, rgb, {"label": label})
    hdr = _header(tmp_path / "p.ply")
    assert [l for l in hdr if l.startswith("property")] == [
        "property float x", "property float y", "property float z", "property uchar red",
        "property uchar green", "property uchar blue", "property int label"]
    p = read_ply(tmp_path / "p.ply")
    np.testing.assert_array_equal(np.stack([p["x"], p["y"], p["z"]], 1), xyz)
    np.testing.assert_array_equal(np.stack([p["red"], p["green"], p["blue"]], 1), rgb)
    np.testing.assert_array_equal(p["label"], label)
    with pytest.raises(ValueError):
        write_point_ply(tmp_path / "q.ply", xyz, rgb.astype(np.float32))


def test_read_rejects_ascii(tmp_path):
    (tmp_path / "a.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    with pytest.raises(InputError, match="ascii"):
        read_ply(tmp_path / "a.ply")
