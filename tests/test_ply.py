"""pipeline.scene.ply, the one PLY reader: a mesh reads the same from ascii, little and big endian; faces are triangles;
errors name the file and the element."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.core.errors import InputError
from pipeline.scene.ply import read_ply_mesh, read_ply_vertices
from pipeline.synth.io import write_ply

HEAD = ("ply\nformat {}\nelement vertex 3\nproperty float x\nproperty uchar red\nelement face {}\n"
        "property list uchar int vertex_indices\nend_header\n")
V = np.array([(0.5, 1), (-2.0, 200), (3.25, 7)], dtype=[("x", "<f4"), ("red", "u1")])


def _faces(faces: list[list[int]], order: str, count: int = 3) -> bytes:
    fr = np.empty(len(faces), dtype=[("n", "u1"), ("v", order + "i4", (3,))])
    fr["n"], fr["v"] = count, faces
    return fr.tobytes()


def test_mesh_reads_the_same_in_every_format(tmp_path: Path) -> None:
    write_ply(tmp_path / "le.ply", V, np.array([[0, 1, 2], [2, 1, 0]]))
    (tmp_path / "a.ply").write_text(HEAD.format("ascii 1.0", 2) + "0.5 1\n-2 200\n3.25 7\n3 0 1 2\n3 2 1 0\n")
    be = V.astype([("x", ">f4"), ("red", "u1")]).tobytes() + _faces([[0, 1, 2], [2, 1, 0]], ">")
    (tmp_path / "be.ply").write_bytes(HEAD.format("binary_big_endian 1.0", 2).encode() + be)
    ref_v, ref_f = read_ply_mesh(tmp_path / "le.ply")
    np.testing.assert_array_equal(ref_f, [[0, 1, 2], [2, 1, 0]])
    assert ref_f.dtype == np.int64
    for name in ("a.ply", "be.ply"):
        v, f = read_ply_mesh(tmp_path / name)
        assert list(v) == ["x", "red"] and v["x"].dtype == np.float32 and v["red"].dtype == np.uint8
        for k in v:
            np.testing.assert_array_equal(v[k], ref_v[k])
        np.testing.assert_array_equal(f, ref_f)
    write_ply(tmp_path / "pts.ply", V)
    assert read_ply_mesh(tmp_path / "pts.ply")[1] is None


def test_errors_name_the_file_and_the_element(tmp_path: Path) -> None:
    quad = HEAD.format("binary_little_endian 1.0", 1).encode() + V.tobytes() + _faces([[0, 1, 2]], "<", count=4)
    (tmp_path / "quad.ply").write_bytes(quad)
    with pytest.raises(InputError, match=r"quad\.ply: face element: only triangles .*face 0 has 4 vertices"):
        read_ply_mesh(tmp_path / "quad.ply")
    np.testing.assert_array_equal(read_ply_vertices(tmp_path / "quad.ply")["x"], V["x"])  # faces after: not read
    (tmp_path / "aq.ply").write_text(HEAD.format("ascii 1.0", 1) + "0 0\n1 1\n2 2\n4 0 1 2 0\n")
    with pytest.raises(InputError, match=r"aq\.ply: face element: only triangles"):
        read_ply_mesh(tmp_path / "aq.ply")
    (tmp_path / "short.ply").write_bytes(quad[:-5])
    with pytest.raises(InputError, match=r"short\.ply: PLY is truncated \(8 of 13 face bytes\)"):
        read_ply_mesh(tmp_path / "short.ply")
    (tmp_path / "first.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement face 1\nproperty list "
                                         b"uchar int vertex_indices\nelement vertex 0\nproperty float x\nend_header\n")
    with pytest.raises(InputError, match=r"first\.ply: element 'face' has a list property"):
        read_ply_vertices(tmp_path / "first.ply")
    (tmp_path / "t.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty half x\nend_header\n")
    with pytest.raises(InputError, match=r"t\.ply: element 'vertex': unknown PLY property type 'half'"):
        read_ply_vertices(tmp_path / "t.ply")
