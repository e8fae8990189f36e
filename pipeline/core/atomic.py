"""Atomic outputs: every file or folder a stage hands to DVC appears complete or not at all.

Each output is written into a hidden temporary sibling (`.NAME.tmp-PID`) and renamed into place; a folder that
already exists is first moved aside (`.NAME.old-PID`) and removed after the new one is in place. A killed writer
leaves only temporaries, which the next writer of that path removes (or, killed between the two renames, puts the
complete old folder back). The Zarr stores (pipeline.core.store) follow the same protocol.

A write that fails (disk full, read-only folder) removes its temporary and raises `OutputError` naming the path
and the cause ("no space left on device"), which the CLI prints as one line.
"""

from __future__ import annotations

import csv
import io
import os
import shutil
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

from pipeline.core.errors import OutputError


def tmp_sibling(path: Path, kind: str = "tmp") -> Path:
    path = Path(path)
    return path.parent / f".{path.name}.{kind}-{os.getpid()}"


def alive(p: Path) -> bool:
    """Whether the writer that made `p` (named ...-PID) is another live process."""
    try:
        pid = int(p.name.rsplit("-", 1)[1])
    except (IndexError, ValueError):
        return False
    if pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    else:
        try:
            p.unlink()
        except FileNotFoundError:
            pass


def clean_stale(path: Path) -> None:
    """Remove temporaries left by killed writers (their pid is gone); a live writer's are left alone."""
    path = Path(path)
    for p in path.parent.glob(f".{path.name}.tmp-*"):
        if not alive(p):
            _remove(p)
    for p in path.parent.glob(f".{path.name}.old-*"):
        if alive(p):
            continue
        if path.exists():
            _remove(p)
        else:  # killed between the two renames: the old output is complete, put it back
            os.replace(p, path)


def output_error(path: Path, e: OSError) -> OutputError:
    cause = (e.strerror or str(e) or type(e).__name__).lower()
    return OutputError(f"{path}: cannot write ({cause})")


@contextmanager
def _removed_on_error(tmp: Path, path: Path) -> Iterator[None]:
    """Any failure of the block removes the temporary `tmp`; a file-system one becomes an OutputError naming `path`."""
    try:
        yield
    except OSError as e:
        _remove(tmp)
        raise output_error(path, e) from None
    except BaseException:
        _remove(tmp)
        raise


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yield a temporary sibling path to write `path` through; renamed into place when the block succeeds."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise output_error(path.parent, e) from None
    clean_stale(path)
    tmp = tmp_sibling(path)
    _remove(tmp)
    with _removed_on_error(tmp, path):
        yield tmp
        os.replace(tmp, path)


@contextmanager
def atomic_open(path: Path, mode: str = "w", **kw: Any) -> Iterator[IO]:
    """`open(path, mode)` through a temporary sibling (text modes default to UTF-8 and newline='')."""
    if "b" not in mode:
        kw.setdefault("encoding", "utf-8")
        kw.setdefault("newline", "")
    with atomic_path(path) as tmp:
        with open(tmp, mode, **kw) as f:
            yield f


def write_text(path: Path, text: str) -> None:
    with atomic_open(path, "w") as f:
        f.write(text)


def write_csv(path: Path, header: Sequence[Any], rows: Iterable[Sequence[Any]]) -> None:
    """The one CSV writer of the stages (dvc plots reads these): csv.writer's default dialect (comma, CRLF line
    ends, minimal quoting), UTF-8, written atomically. Cells are written as given (None as an empty cell), so the
    caller formats its numbers."""
    with atomic_open(path, "w") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)


def save_torch_atomic(obj: Any, path: Path, what: str = "checkpoint") -> None:
    """torch.save into memory, then write through a temporary sibling: a full disk gives an OSError of our own
    write (not PyTorch's "unexpected pos" from its zip writer), the temporary is removed, and the error names it."""
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    try:
        with atomic_open(path, "wb") as f:
            f.write(buf.getbuffer())
    except OutputError as e:
        raise OutputError(f"{what} {e}") from None


@contextmanager
def atomic_dir(path: Path) -> Iterator[Path]:
    """Yield an empty temporary folder; when the block succeeds it replaces the folder `path` whole (the old one
    stays complete until the new one is in place)."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        clean_stale(path)
        tmp = tmp_sibling(path)
        _remove(tmp)
        tmp.mkdir()
    except OSError as e:
        raise output_error(path, e) from None
    with _removed_on_error(tmp, path):
        yield tmp
        old = tmp_sibling(path, "old")
        if path.exists() or path.is_symlink():
            os.replace(path, old)
        os.replace(tmp, path)
        _remove(old)
