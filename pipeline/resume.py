"""Per-item checkpoints so long per-view stages (segment, embed) resume after a kill instead of starting over.

Each finished item is one `.npz` written to a temporary name and renamed (a killed write leaves no torn file).
The folder records a hash of the inputs and parameters; a checkpoint made under other settings is discarded.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np


def config_hash(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


class ItemCheckpoints:
    def __init__(self, folder: Path, key: Any):
        self.folder = Path(folder)
        self.key = config_hash(key)
        meta = self.folder / "key.json"
        if self.folder.exists():
            try:
                ok = json.loads(meta.read_text()).get("key") == self.key
            except (OSError, ValueError):
                ok = False
            if not ok:
                shutil.rmtree(self.folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        meta.write_text(json.dumps({"key": self.key}))
        self.resumed = len(self.finished())

    def _path(self, i: int) -> Path:
        return self.folder / f"{i:06d}.npz"

    def finished(self) -> list[int]:
        return sorted(int(p.stem) for p in self.folder.glob("[0-9]*.npz"))

    def done(self, i: int) -> bool:
        return self._path(i).is_file()

    def save(self, i: int, **arrays: np.ndarray) -> None:
        tmp = self.folder / f".{i:06d}.tmp.npz"
        np.savez(tmp, **arrays)
        os.replace(tmp, self._path(i))

    def load(self, i: int) -> dict[str, np.ndarray]:
        with np.load(self._path(i), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}

    def clear(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)
