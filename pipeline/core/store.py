"""Zarr v3 artifact stores: schema-checked, compressed, coarsely chunked, committed atomically.

Why this shape:
- DVC hashes every file of a directory output, so each array is cut into a handful of ~32 MB chunks (a store is
  tens of files, not thousands).
- A stage writes into a hidden temporary sibling and renames it into place only when every field is written and
  validated, so a killed run leaves either no store or the complete previous one — never a torn one.
- Attributes record stage, resolved params, schema name/version and package version, and nothing time- or
  machine-dependent, so the same inputs and params give byte-identical stores (DVC hashes stay stable).
- The root attributes also hold the store's manifest (every file's size and BLAKE2b digest, written at commit).
  `open_store` checks that every listed file is there with its size, and every read checks the digest, so a
  deleted, truncated or bit-flipped chunk is one error naming store, array and chunk — never fill values.
  The manifest's hash is the store's content key (`Store.content_hash`), which resume checkpoints are keyed on.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import ZstdCodec
from zarr.storage import LocalStore

from pipeline import __version__
from pipeline.core.atomic import clean_stale as _clean_stale
from pipeline.core.errors import StoreError

CHUNK_BYTES = 32 * 2**20
MANIFEST = "manifest"  # root attribute: {relative file path: [size in bytes, blake2b-128 hex]}
STR = "str"  # dtype tag for variable-length UTF-8 text arrays


@dataclass(frozen=True)
class Field:
    """One array of a store: name, dtype and shape pattern (ints are fixed sizes, strings are shared symbols)."""

    name: str
    dtype: str
    shape: tuple[int | str, ...]
    optional: bool = False


@dataclass(frozen=True)
class Schema:
    name: str
    version: int
    fields: tuple[Field, ...]
    attrs: tuple[str, ...] = ()  # attribute keys that must be present
    prefixes: tuple[str, ...] = ()  # extra arrays named "<prefix><anything>" (e.g. a model's state dict)

    def field(self, name: str) -> Field:
        for f in self.fields:
            if f.name == name:
                return f
        raise KeyError(name)


def _chunks(shape: tuple[int, ...], itemsize: int) -> tuple[int, ...]:
    """Chunk along axis 0 only, ~CHUNK_BYTES per chunk (whole array if small)."""
    if not shape:
        return ()
    row = max(1, int(np.prod(shape[1:], dtype=np.int64)) * itemsize)
    n0 = max(1, min(shape[0], CHUNK_BYTES // row))
    return (n0, *[max(1, s) for s in shape[1:]])


def _check(schema: Schema, where: str, arrays: Mapping[str, tuple[tuple[int, ...], str]]) -> dict[str, int]:
    """Validate names/dtypes/shapes against the schema; returns the resolved symbolic sizes."""
    sizes: dict[str, int] = {}
    for f in schema.fields:
        if f.name not in arrays:
            if f.optional:
                continue
            raise StoreError(f"{where}: field '{f.name}' is missing")
        shape, dtype = arrays[f.name]
        if dtype != f.dtype:
            raise StoreError(f"{where}: field '{f.name}' has dtype {dtype}, expected {f.dtype}")
        if len(shape) != len(f.shape):
            raise StoreError(f"{where}: field '{f.name}' has {len(shape)} dims {tuple(shape)}, expected "
                             f"{len(f.shape)} {f.shape}")
        for ax, (got, want) in enumerate(zip(shape, f.shape)):
            if isinstance(want, int):
                if got != want:
                    raise StoreError(f"{where}: field '{f.name}' axis {ax} is {got}, expected {want}")
            elif sizes.setdefault(want, got) != got:
                raise StoreError(f"{where}: field '{f.name}' axis {ax} ({want}) is {got}, but {want} = "
                                 f"{sizes[want]} elsewhere in the store")
    extra = sorted(n for n in set(arrays) - {f.name for f in schema.fields}
                   if not any(n.startswith(p) for p in schema.prefixes))
    if extra:
        raise StoreError(f"{where}: field '{extra[0]}' is not in schema {schema.name} v{schema.version}")
    return sizes


def _dtype_tag(arr: Any) -> str:
    dt = np.dtype(arr.dtype) if not isinstance(arr, zarr.Array) else arr.dtype
    if getattr(dt, "kind", "") in ("U", "T", "O") or str(dt).startswith("<U") or "String" in type(dt).__name__:
        return STR
    return str(np.dtype(dt))


def _json_safe(obj: Any) -> Any:
    return json.loads(json.dumps(obj, sort_keys=True, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


class StoreWriter:
    """Write a store field by field into a temporary sibling; `commit()` validates and renames it into place.

    Use as a context manager: leaving the block with an exception removes the temporary store.
    Large fields can be created empty with `create()` and filled slab by slab (write whole chunks along axis 0).
    """

    def __init__(self, path: Path, schema: Schema, *, stage: str, params: Any, attrs: Mapping[str, Any] | None = None):
        self.path = Path(path)
        self.schema = schema
        self.path.parent.mkdir(parents=True, exist_ok=True)
        _clean_stale(self.path)
        self.tmp = self.path.parent / f".{self.path.name}.tmp-{os.getpid()}"
        if self.tmp.exists():
            shutil.rmtree(self.tmp)
        self.root = zarr.open_group(str(self.tmp), mode="w", zarr_format=3)
        meta = {"stage": stage, "schema": schema.name, "schema_version": schema.version,
                "package_version": __version__, "params": _json_safe(params)}
        meta.update(_json_safe(dict(attrs or {})))
        self.root.attrs.update(meta)
        self._done = False

    def _field(self, name: str, dtype: str | None = None) -> Field:
        if any(name.startswith(p) for p in self.schema.prefixes):
            return Field(name, dtype or "float32", ())
        return self.schema.field(name)

    def create(self, name: str, shape: tuple[int, ...], dtype: str) -> zarr.Array:
        f = self._field(name, dtype)
        if dtype != f.dtype:
            raise TypeError(f"{name}: dtype {dtype} != schema {f.dtype}")  # a bug, not user input
        zdtype = str if dtype == STR else dtype
        itemsize = 16 if dtype == STR else np.dtype(dtype).itemsize
        return self.root.create_array(name, shape=tuple(int(s) for s in shape), dtype=zdtype,
                                      chunks=_chunks(tuple(shape), itemsize), compressors=ZstdCodec(level=3),
                                      fill_value="" if dtype == STR else 0)

    def write(self, name: str, data: Any) -> None:
        f = self._field(name, _dtype_tag(np.asarray(data)) if not isinstance(data, list) else STR)
        if f.dtype == STR:
            arr = np.asarray(list(data), dtype=object).astype(str) if len(data) else np.zeros((0,), dtype="<U1")
        else:
            arr = np.ascontiguousarray(np.asarray(data))
        tag = _dtype_tag(arr)
        if tag != f.dtype:
            raise StoreError(f"{self.path}: field '{name}' has dtype {tag}, expected {f.dtype}")
        z = self.create(name, arr.shape, f.dtype)
        if arr.size:
            z[...] = arr

    def set_attrs(self, **attrs: Any) -> None:
        self.root.attrs.update(_json_safe(attrs))

    def commit(self) -> None:
        arrays = {name: (tuple(a.shape), _dtype_tag(a)) for name, a in self.root.arrays()}
        _check(self.schema, str(self.path), arrays)
        missing = [k for k in self.schema.attrs if k not in self.root.attrs]
        if missing:
            raise StoreError(f"{self.path}: attribute '{missing[0]}' is missing")
        self.root.attrs.update({MANIFEST: _manifest(self.tmp)})
        old = self.path.parent / f".{self.path.name}.old-{os.getpid()}"
        if self.path.exists():
            os.replace(self.path, old)
        os.replace(self.tmp, self.path)
        if old.exists():
            shutil.rmtree(old)
        self._done = True

    def abort(self) -> None:
        if self.tmp.exists():
            shutil.rmtree(self.tmp, ignore_errors=True)

    def __enter__(self) -> "StoreWriter":
        return self

    def __exit__(self, exc_type: Any, *exc: Any) -> None:
        if exc_type is None and not self._done:
            try:
                self.commit()
            except BaseException:
                self.abort()
                raise
        elif exc_type is not None:
            self.abort()


def _digest(data: bytes) -> str:
    return hashlib.blake2b(data, digest_size=16).hexdigest()


def _manifest(folder: Path) -> dict[str, list]:
    """Size and digest of every file of a store but the root zarr.json (which holds this manifest)."""
    out = {}
    for p in sorted(Path(folder).rglob("*")):
        rel = p.relative_to(folder).as_posix()
        if p.is_file() and rel != "zarr.json":
            data = p.read_bytes()
            out[rel] = [len(data), _digest(data)]
    return out


def _where(rel: str) -> str:
    """'images/c/3/0/0/0' -> "array 'images', chunk 3.0.0.0" (or "array 'images' metadata")."""
    parts = rel.split("/")
    if parts[-1] == "zarr.json":
        return f"array '{'/'.join(parts[:-1])}' metadata"
    if "c" in parts:
        i = len(parts) - 1 - parts[::-1].index("c")
        return f"array '{'/'.join(parts[:i])}', chunk {'.'.join(parts[i + 1:]) or '0'}"
    return f"file '{rel}'"


class VerifiedStore(LocalStore):
    """A read-only LocalStore that checks every file it reads against the store's manifest: a listed file that is
    missing, or whose bytes differ, raises StoreError instead of reading as fill values or failing in zstd."""

    def __init__(self, root: Path | str, *, read_only: bool = True, manifest: Mapping[str, Any] | None = None,
                 label: str | None = None) -> None:
        super().__init__(root, read_only=read_only)
        self.manifest = dict(manifest or {})
        self.label = label or str(root)
        self._verified: set[str] = set()  # a committed store never changes in place: check each file once

    def with_read_only(self, read_only: bool = False) -> "VerifiedStore":
        return VerifiedStore(self.root, read_only=read_only, manifest=self.manifest, label=self.label)

    async def get(self, key: str, prototype: Any = None, byte_range: Any = None) -> Any:
        buf = await super().get(key, prototype, byte_range)
        want = self.manifest.get(key)
        if want is None:
            return buf
        if buf is None:
            raise StoreError(f"{self.label}: {_where(key)} is missing ({key}); the store is damaged, rerun the "
                             "stage that writes it")
        if byte_range is None and key not in self._verified:
            data = buf.to_bytes()
            if len(data) != want[0] or _digest(data) != want[1]:
                raise StoreError(f"{self.label}: {_where(key)} is corrupt ({key}: checksum mismatch); the store "
                                 "is damaged, rerun the stage that writes it")
            self._verified.add(key)
        return buf


def write_store(path: Path, schema: Schema, arrays: Mapping[str, Any], *, stage: str, params: Any,
                attrs: Mapping[str, Any] | None = None) -> None:
    """Write all fields at once and commit (small stores)."""
    with StoreWriter(path, schema, stage=stage, params=params, attrs=attrs) as w:
        for name, data in arrays.items():
            w.write(name, data)


@dataclass
class Store:
    """A validated, read-only store. `store["name"]` reads a whole field as numpy; `store.array(name)` is lazy."""

    path: Path
    schema: Schema
    group: Any
    sizes: dict[str, int] = field(default_factory=dict)

    @property
    def attrs(self) -> dict[str, Any]:
        return dict(self.group.attrs)

    def __contains__(self, name: str) -> bool:
        return name in self.group

    def array(self, name: str) -> zarr.Array:
        if name not in self.group:
            raise StoreError(f"{self.path}: field '{name}' is missing")
        return self.group[name]

    def prefixed(self, prefix: str) -> dict[str, np.ndarray]:
        """All arrays named `<prefix>...`, keyed by the rest of the name."""
        return {n[len(prefix):]: np.asarray(a[...]) for n, a in sorted(self.group.arrays()) if n.startswith(prefix)}

    def __getitem__(self, name: str) -> np.ndarray:
        a = self.array(name)
        out = a[...]
        if not any(name.startswith(p) for p in self.schema.prefixes) and self.schema.field(name).dtype == STR:
            return np.array([str(v) for v in np.asarray(out).ravel()], dtype=object).reshape(np.shape(out))
        return np.asarray(out)

    def names(self, name: str) -> list[str]:
        return [str(s) for s in self[name]]

    def content_hash(self) -> str:
        """A key of the store's content: the hash of its root metadata, whose manifest digests every other file
        (so two stores with the same key hold the same bytes, wherever they live)."""
        return hashlib.sha256((self.path / "zarr.json").read_bytes()).hexdigest()[:16]


def open_store(path: Path, schema: Schema) -> Store:
    """Open and validate names, shapes, dtypes and schema version up front; errors name the store and field."""
    path = Path(path)
    if not (path / "zarr.json").is_file():
        raise StoreError(f"{path}: store not found (run the stage that writes it first)")
    try:
        meta = json.loads((path / "zarr.json").read_bytes())
        manifest = meta["attributes"][MANIFEST]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise StoreError(f"{path}: no readable chunk manifest in zarr.json ({type(e).__name__}; a store written "
                         "by an older opengaff or a damaged one: rerun the stage that writes it)") from None
    if not isinstance(manifest, dict):
        raise StoreError(f"{path}: the chunk manifest in zarr.json is not a mapping; rerun the stage that writes it")
    for rel, entry in sorted(manifest.items()):  # every chunk there, at its size (a stat each; digests per read)
        try:
            size = (path / rel).stat().st_size
        except OSError:
            raise StoreError(f"{path}: {_where(rel)} is missing ({rel}); the store is damaged, rerun the stage "
                             "that writes it") from None
        if size != entry[0]:
            raise StoreError(f"{path}: {_where(rel)} is {size} bytes, the manifest says {entry[0]} ({rel}); the "
                             "store is damaged, rerun the stage that writes it")
    try:
        g = zarr.open_group(store=VerifiedStore(path, manifest=manifest, label=str(path)), mode="r")
    except StoreError:
        raise
    except Exception as e:  # corrupt metadata
        raise StoreError(f"{path}: not a readable Zarr store ({type(e).__name__}: {e})") from None
    attrs = dict(g.attrs)
    if attrs.get("schema") != schema.name:
        raise StoreError(f"{path}: attribute 'schema' is {attrs.get('schema')!r}, expected {schema.name!r}")
    if attrs.get("schema_version") != schema.version:
        raise StoreError(f"{path}: attribute 'schema_version' is {attrs.get('schema_version')!r}, expected "
                         f"{schema.version} (rerun the stage that writes it)")
    for k in schema.attrs:
        if k not in attrs:
            raise StoreError(f"{path}: attribute '{k}' is missing")
    arrays = {name: (tuple(a.shape), _dtype_tag(a)) for name, a in g.arrays()}
    sizes = _check(schema, str(path), arrays)
    return Store(path, schema, g, sizes)
