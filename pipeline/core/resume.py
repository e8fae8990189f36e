"""Per-item checkpoints so long per-view stages (segment, embed) resume after a kill instead of starting over.

Each finished item is one `.npz` written to a temporary name and renamed (a killed write leaves no torn file).
The folder records a hash of its key: the parameters and the content hashes of the input stores
(`Store.content_hash`, a digest of every chunk), so a checkpoint made from other settings *or other input bytes*
is discarded, never mixed with fresh work. An unreadable item file (truncated, foreign, not an npz) is reported,
removed and recomputed: a broken checkpoint never blocks a rerun.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.core.progress import log


def config_hash(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def files_digest(*paths: Path) -> str:
    """Content hash of input files (a folder counts as all files under it): the scene files a backend reads
    besides the stores (the oracle's masks, its object names), so a checkpoint of other inputs is never resumed."""
    h = hashlib.blake2b(digest_size=16)
    for root in paths:
        root = Path(root)
        files = sorted(q for q in root.rglob("*") if q.is_file()) if root.is_dir() else [root]
        for f in files:
            h.update(os.fsencode(f.relative_to(root.parent)) + b"\0")
            h.update(f.read_bytes() if f.is_file() else b"<missing>")
            h.update(b"\0")
    return h.hexdigest()


def _readable(path: Path) -> str | None:
    """None if `path` loads as a plain npz (no pickles), else the reason it does not."""
    try:
        with np.load(path, allow_pickle=False) as z:
            for k in z.files:
                z[k]
    except Exception as e:  # any failure to read it is a broken checkpoint, whatever numpy raises
        return f"{type(e).__name__}: {str(e).splitlines()[0][:120] if str(e) else ''}"
    return None


class ItemCheckpoints:
    def __init__(self, folder: Path, key: Any, *, label: str = "resume"):
        self.folder = Path(folder)
        self.key = config_hash(key)
        meta = self.folder / "key.json"
        if self.folder.exists():
            try:
                ok = json.loads(meta.read_text()).get("key") == self.key
            except (OSError, ValueError, AttributeError):
                ok = False
            if not ok:
                if self.finished():
                    log(f"[{label}] {self.folder}: checkpoints are from other inputs or settings; starting afresh")
                shutil.rmtree(self.folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        meta.write_text(json.dumps({"key": self.key}))
        for i in self.finished():
            why = _readable(self._path(i))
            if why is not None:
                log(f"[{label}] {self._path(i)}: unreadable checkpoint ({why}); redoing that item")
                self._path(i).unlink()
        self.resumed = len(self.finished())

    def _path(self, i: int) -> Path:
        return self.folder / f"{i:06d}.npz"

    def finished(self) -> list[int]:
        return sorted(int(p.stem) for p in self.folder.glob("[0-9]*.npz") if p.stem.isdigit())

    def done(self, i: int) -> bool:
        return self._path(i).is_file()

    def save(self, i: int, **arrays: np.ndarray) -> None:
        tmp = self.folder / f".{i:06d}.tmp.npz"
        try:
            np.savez(tmp, **arrays)
            os.replace(tmp, self._path(i))
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise

    def load(self, i: int) -> dict[str, np.ndarray]:
        with np.load(self._path(i), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}

    def clear(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)
