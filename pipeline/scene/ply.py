"""PLY files, read and written in one place (numpy only, so the import stage and the synthetic generator use it
without importing torch).

Reading: ScanNet meshes and label files (ascii or binary, either byte order), the synthetic scenes' meshes, and the
files written here. The `vertex` element's scalar properties and, for read_ply_mesh, a `face` element of triangles.
Elements are read in file order up to the last one asked for and later ones are never parsed, so a mesh whose faces
this reader does not handle still gives its vertices. A binary element before a wanted one is skipped by its size,
which needs scalar properties; ascii skips by lines, whatever the element holds.

Writing: the standard 3DGS splat layout (what SuperSplat, antimatter15, gsplat's viewer ... open) and plain coloured
point clouds (for predicted-label exports). Binary little endian, one `vertex` element, scalar properties only, to a
temporary sibling renamed into place.

3DGS splat layout (INRIA `save_ply`): x y z nx ny nz f_dc_0..2 f_rest_0..(3(K-1)-1) opacity scale_0..2 rot_0..3
  f_rest is channel-major: all K-1 coefficients of R, then G, then B (shN [N,K-1,3] transposed to [N,3,K-1]);
  opacity is the logit, scales are log, rot is wxyz (unnormalised, as trained).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import BinaryIO

import numpy as np

from pipeline.core.errors import InputError

_PLY_TYPES = {"char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4", "uint": "u4",
              "float": "f4", "double": "f8", "int8": "i1", "uint8": "u1", "int16": "i2", "uint16": "u2",
              "int32": "i4", "uint32": "u4", "float32": "f4", "float64": "f8"}
_ORDER = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}

# one element of the header: (name, count, [(property, numpy type, or (count type, item type) for a list)])
_Element = tuple[str, int, list[tuple[str, str | tuple[str, str]]]]


def read_ply_vertices(path: str | Path, *, allow_ascii: bool = True) -> dict[str, np.ndarray]:
    """The `vertex` element -> {property: array [N]} in file order and native byte order."""
    return _read(Path(path), faces=False, allow_ascii=allow_ascii)[0]


def read_ply_mesh(path: str | Path) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
    """Vertices as read_ply_vertices, and the triangles [F, 3] int64 (None when the file has no `face` element)."""
    return _read(Path(path), faces=True, allow_ascii=True)


def _read(path: Path, faces: bool, allow_ascii: bool) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
    try:
        f = open(path, "rb")
    except FileNotFoundError:
        raise InputError(f"{path}: PLY file not found") from None
    with f:
        fmt, elems = _header(f, path)
        formats = [k for k in _ORDER if allow_ascii or k != "ascii"]
        if fmt not in formats:
            raise InputError(f"{path}: PLY format {fmt!r} unsupported ({', '.join(formats)})")
        names = [e[0] for e in elems]
        if "vertex" not in names:
            raise InputError(f"{path}: PLY has no 'vertex' element")
        if any(not isinstance(t, str) for _, t in elems[names.index("vertex")][2]):
            raise InputError(f"{path}: vertex element has a list property (unsupported)")
        want = {"vertex"} | ({"face"} if faces and "face" in names else set())
        if "face" in want:
            _face_types(elems[names.index("face")], path)  # fail before reading (ascii never asks the types)
        last = max(names.index(w) for w in want)
        got = (_ascii(f.read(), path, elems[: last + 1], want) if fmt == "ascii"
               else _binary(f, path, elems[: last + 1], want, _ORDER[fmt]))
    return got["vertex"], got.get("face")


def _header(f: BinaryIO, path: Path) -> tuple[str | None, list[_Element]]:
    if f.readline().strip() != b"ply":
        raise InputError(f"{path}: not a PLY file (first line is not 'ply')")
    fmt, elems = None, []
    while True:
        line = f.readline()
        if not line:
            raise InputError(f"{path}: PLY header has no end_header")
        tok = line.decode("ascii", "replace").split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "end_header":
            return fmt, elems
        try:
            if tok[0] == "format":
                fmt = tok[1]
            elif tok[0] == "element":
                if int(tok[2]) < 0:
                    raise ValueError
                elems.append((tok[1], int(tok[2]), []))
            elif tok[0] == "property":
                is_list = tok[1] == "list"
                if len(tok) != (5 if is_list else 3) or tok[-1] in dict(elems[-1][2]):
                    raise ValueError
                ts = tok[2:4] if is_list else tok[1:2]
                for t in ts:
                    if t not in _PLY_TYPES:
                        raise InputError(f"{path}: element {elems[-1][0]!r}: unknown PLY property type {t!r}")
                t = tuple(_PLY_TYPES[t] for t in ts) if is_list else _PLY_TYPES[ts[0]]
                elems[-1][2].append((tok[-1], t))
        except (IndexError, ValueError):
            raise InputError(f"{path}: malformed PLY header line {line.strip()[:80]!r}") from None


def _face_types(elem: _Element, path: Path) -> tuple[str, str]:
    """(count type, index type) of a face element that is one list of integer vertex indices."""
    props = elem[2]
    if len(props) == 1 and not isinstance(props[0][1], str) and all(np.dtype(t).kind in "iu" for t in props[0][1]):
        return props[0][1]
    raise InputError(f"{path}: face element: properties {[p for p, _ in props]} unsupported "
                     "(one list of integer vertex indices expected)")


def _binary(f: BinaryIO, path: Path, elems: list[_Element], want: set[str], order: str) -> dict:
    out: dict = {}
    for name, n, props in elems:
        if name == "face" and "face" in want:
            count_t, index_t = _face_types((name, n, props), path)
            dt = np.dtype([("n", count_t), ("v", index_t, (3,))])
        elif any(not isinstance(t, str) for _, t in props):
            raise InputError(f"{path}: element {name!r} has a list property and comes before an element that is "
                             "read (unsupported in binary PLY)")
        else:
            dt = np.dtype([(p, t) for p, t in props])
        dt = dt.newbyteorder(order)
        if name not in want:
            f.seek(n * dt.itemsize, 1)
            continue
        buf = f.read(n * dt.itemsize)
        if len(buf) < n * dt.itemsize:
            raise InputError(f"{path}: PLY is truncated ({len(buf)} of {n * dt.itemsize} {name} bytes)")
        rec = np.frombuffer(buf, dtype=dt, count=n)
        if name == "vertex":
            out[name] = {p: rec[p].astype(rec.dtype[p].newbyteorder("=")) for p in dt.names}
        else:
            bad = np.flatnonzero(rec["n"] != 3)
            if len(bad):
                raise InputError(f"{path}: face element: only triangles are supported (face {bad[0]} has "
                                 f"{rec['n'][bad[0]]} vertices)")
            out[name] = rec["v"].astype(np.int64)
    return out


def _ascii(body: bytes, path: Path, elems: list[_Element], want: set[str]) -> dict:
    lines = [ln for ln in body.decode("ascii", "replace").splitlines() if ln.strip()]
    out: dict = {}
    at = 0
    for name, n, props in elems:
        rows, at = lines[at: at + n], at + n
        if name not in want:
            continue
        if len(rows) < n:
            raise InputError(f"{path}: PLY is truncated ({len(rows)} of {n} {name} lines)")
        tok = [ln.split() for ln in rows]
        if name == "vertex":
            try:
                vals = np.array(tok, dtype=np.float64).reshape(n, len(props))  # [N, props]
            except ValueError:
                raise InputError(f"{path}: vertex lines do not each hold {len(props)} numbers") from None
            out[name] = {p: vals[:, k].astype(t) for k, (p, t) in enumerate(props)}
        else:
            bad = next((i for i, t in enumerate(tok) if len(t) != 4 or t[0] != "3"), None)
            if bad is not None:
                raise InputError(f"{path}: face element: only triangles are supported (face {bad} is "
                                 f"{rows[bad].strip()[:80]!r})")
            try:
                out[name] = np.array(tok, dtype=np.int64).reshape(n, 4)[:, 1:].copy()
            except ValueError:
                raise InputError(f"{path}: face element: lines hold non-integer vertex indices") from None
    return out


_NP_TO_PLY = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
              "f4": "float", "f8": "double"}


def write_ply(path: str | Path, props: dict[str, np.ndarray]) -> None:
    """Write one vertex element whose properties are the given 1-D arrays (in dict order, dtype kept)."""
    path = Path(path)
    names = list(props)
    n = len(next(iter(props.values()))) if props else 0
    codes = []
    for k in names:
        a = np.asarray(props[k])
        if a.ndim != 1 or len(a) != n:
            raise ValueError(f"PLY property {k!r} must be 1-D with {n} rows, got shape {a.shape}")
        code = f"{a.dtype.kind}{a.dtype.itemsize}"
        if code not in _NP_TO_PLY:
            raise ValueError(f"PLY property {k!r}: dtype {a.dtype} has no PLY type")
        codes.append(code)
    rec = np.empty(n, dtype=[(k, "<" + c) for k, c in zip(names, codes)])
    for k in names:
        rec[k] = props[k]
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property {_NP_TO_PLY[c]} {k}" for k, c in zip(names, codes)]
    header.append("end_header")
    tmp = path.with_name(path.name + ".tmp")
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(tmp, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(rec.tobytes())
    os.replace(tmp, path)


def read_ply(path: str | Path) -> dict[str, np.ndarray]:
    """The vertex properties of a binary PLY -> {name: array [N]}. Ascii is refused: splat files are binary, and an
    ascii one is parsed through Python strings (about 15 s and 7 GB per million 3DGS splats)."""
    return read_ply_vertices(path, allow_ascii=False)


def write_gaussian_ply(path: str | Path, means: np.ndarray, quats: np.ndarray, scales: np.ndarray,
                       opacities: np.ndarray, sh0: np.ndarray, shN: np.ndarray) -> None:
    """Export raw (stored) Gaussian parameters as a standard 3DGS PLY (see module docstring for the layout)."""
    n = len(means)
    f32 = lambda a: np.ascontiguousarray(a, dtype=np.float32)  # noqa: E731
    props: dict[str, np.ndarray] = {}
    for i, c in enumerate("xyz"):
        props[c] = f32(means[:, i])
    for c in ("nx", "ny", "nz"):
        props[c] = np.zeros(n, np.float32)
    dc = f32(sh0).reshape(n, 3)
    for i in range(3):
        props[f"f_dc_{i}"] = dc[:, i]
    k1 = int(np.asarray(shN).shape[1]) if np.asarray(shN).ndim == 3 else 0  # K-1 (explicit: N may be 0)
    rest = f32(shN).reshape(n, k1, 3).transpose(0, 2, 1).reshape(n, 3 * k1)  # [N, 3(K-1)] channel-major
    for i in range(rest.shape[1]):
        props[f"f_rest_{i}"] = rest[:, i]
    props["opacity"] = f32(opacities).reshape(n)
    for i in range(3):
        props[f"scale_{i}"] = f32(scales[:, i])
    for i in range(4):
        props[f"rot_{i}"] = f32(quats[:, i])
    write_ply(path, props)


def write_selected_gaussians(path: str | Path, gaussians, selected) -> int:
    """The selected Gaussians (bool [N]) of a scene's raw parameters (torch tensors or arrays) as a 3DGS PLY: what
    `ask` writes and the viewer exports. -> how many were written."""
    def arr(x) -> np.ndarray:
        return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)

    idx = np.flatnonzero(arr(selected))  # [n]
    a = {k: arr(gaussians[k])[idx] for k in ("means", "quats", "scales", "opacities", "sh0", "shN")}
    write_gaussian_ply(path, a["means"], a["quats"], a["scales"], a["opacities"], a["sh0"], a["shN"])
    return len(idx)


def read_gaussian_ply(path: str | Path) -> dict[str, np.ndarray]:
    """Read a 3DGS PLY back into raw arrays {means, quats, scales, opacities, sh0 [N,1,3], shN [N,K-1,3]}."""
    p = read_ply(path)
    try:
        n = len(p["x"])
        n_rest = len([k for k in p if k.startswith("f_rest_")])
        rest = np.stack([p[f"f_rest_{i}"] for i in range(n_rest)], 1) if n_rest else np.zeros((n, 0), np.float32)
        return {
            "means": np.stack([p["x"], p["y"], p["z"]], 1),
            "quats": np.stack([p[f"rot_{i}"] for i in range(4)], 1),
            "scales": np.stack([p[f"scale_{i}"] for i in range(3)], 1),
            "opacities": p["opacity"],
            "sh0": np.stack([p[f"f_dc_{i}"] for i in range(3)], 1)[:, None, :],
            "shN": rest.reshape(n, 3, n_rest // 3).transpose(0, 2, 1).copy(),
        }
    except KeyError as e:
        raise InputError(f"{path}: 3DGS PLY lacks property {e.args[0]!r}") from None


def write_point_ply(path: str | Path, xyz: np.ndarray, rgb: np.ndarray,
                    extra: dict[str, np.ndarray] | None = None) -> None:
    """Coloured point cloud: x y z (float), red green blue (uchar), then `extra` integer properties (int32),
    e.g. {"label": ...}. MeshLab/CloudCompare/Open3D read it."""
    xyz = np.asarray(xyz, np.float32)
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8:
        raise ValueError("write_point_ply: rgb must be uint8 [N, 3]")
    props = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2],
             "red": rgb[:, 0], "green": rgb[:, 1], "blue": rgb[:, 2]}
    for k, v in (extra or {}).items():
        v = np.asarray(v)
        if not np.issubdtype(v.dtype, np.integer):
            raise ValueError(f"write_point_ply: extra property {k!r} must be integer")
        props[k] = v.astype(np.int32)
    write_ply(path, props)
