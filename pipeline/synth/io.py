"""Byte-deterministic writers (PNG without an encoder choice, Pillow JPEG with fixed settings, JSON, binary PLY); the
atomic output dir is pipeline.core.atomic's."""

from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

import numpy as np
from PIL import Image

from pipeline.core.atomic import atomic_dir  # noqa: F401  (re-exported: the one atomic-output helper, pipeline.core.atomic)
from pipeline.scene.ply import read_ply_mesh as read_ply  # noqa: F401  (re-exported: reads back what write_ply writes)


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png_bytes(arr: np.ndarray) -> bytes:
    """A PNG of uint8 [H, W, 3] RGB or uint16 [H, W] grey whose bytes depend on the pixels only.

    The IDAT zlib stream holds stored (uncompressed) deflate blocks, every row has filter 0, and there is no
    metadata: no encoder makes a choice. Pillow's PNG writer deflates with the zlib it bundles (zlib-ng 2.3.3 in
    Pillow 13.0.0), whose output changes with the Pillow release, so a scene written by another Pillow had other
    bytes (and another DVC md5) for the same pixels. The files are ~2x larger; the scenes are small."""
    if arr.dtype == np.uint16 and arr.ndim == 2:
        rows, depth, color = arr.astype(">u2").reshape(arr.shape[0], -1).view(np.uint8), 16, 0
    elif arr.dtype == np.uint8 and arr.ndim == 3 and arr.shape[2] == 3:
        rows, depth, color = arr.reshape(arr.shape[0], -1), 8, 2
    else:
        raise ValueError(f"write_png: unsupported array {arr.dtype} {arr.shape}")
    h, w = arr.shape[:2]
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rows], axis=1).tobytes()  # filter byte 0 per row
    blocks = [raw[i:i + 65535] for i in range(0, len(raw), 65535)] or [b""]
    z = bytearray(b"\x78\x01")  # zlib header: deflate, 32K window, no dictionary
    for i, b in enumerate(blocks):
        z += struct.pack("<BHH", int(i == len(blocks) - 1), len(b), len(b) ^ 0xFFFF) + b
    z += struct.pack(">I", zlib.adler32(raw) & 0xFFFFFFFF)
    ihdr = struct.pack(">IIBBBBB", w, h, depth, color, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", bytes(z)) + _chunk(b"IEND", b"")


def write_png(path: Path, arr: np.ndarray) -> None:
    """uint8 [H, W, 3] RGB or uint16 [H, W] grey (16-bit PNG), bytes fixed by the pixels (png_bytes)."""
    Path(path).write_bytes(png_bytes(np.ascontiguousarray(arr)))


def write_jpg(path: Path, rgb: np.ndarray, quality: int) -> None:
    Image.fromarray(np.ascontiguousarray(rgb)).save(path, format="JPEG", quality=quality, subsampling=0,
                                                   optimize=False)


def write_json(path: Path, obj: object, indent: int | None = 1) -> None:
    Path(path).write_text(json.dumps(obj, indent=indent) + "\n", encoding="utf-8")


def write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray | None = None) -> None:
    """binary_little_endian PLY. vertices: a structured array (field order = property order), faces [F, 3] int."""
    types = {"f4": "float", "f8": "double", "u1": "uchar", "i1": "char", "u2": "ushort", "i2": "short",
             "u4": "uint", "i4": "int"}
    lines = ["ply", "format binary_little_endian 1.0", f"element vertex {len(vertices)}"]
    for name in vertices.dtype.names or ():
        lines.append(f"property {types[vertices.dtype[name].str[1:]]} {name}")
    if faces is not None:
        lines += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    lines.append("end_header")
    with open(path, "wb") as f:
        f.write(("\n".join(lines) + "\n").encode("ascii"))
        f.write(vertices.astype(vertices.dtype.newbyteorder("<")).tobytes())
        if faces is not None:
            fr = np.empty(len(faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
            fr["n"] = 3
            fr["v"] = faces
            f.write(fr.tobytes())
