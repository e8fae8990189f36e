"""Training checkpoints (stage 1, and stage 2 per level): one torch file holding a resume key and the state.

Written crash-safe (pipeline.core.atomic: a temporary sibling, then a rename; a full disk is one error naming the
file). Read with weights_only=True, so a planted pickle is never run. A file that cannot be read (truncated,
foreign) or was made under another key (other settings or data) is named in the log and ignored: training starts
afresh and replaces it at its first checkpoint, so a broken file never blocks a rerun.
"""

from __future__ import annotations

from pathlib import Path

import torch

from pipeline.core.atomic import save_torch_atomic
from pipeline.core.progress import log


def save_checkpoint(path: Path, key: str, state: dict, what: str) -> None:
    """`state` (tensors, numbers, lists, dicts of them) with its resume `key`; `what` names it in an error."""
    save_torch_atomic({"key": key, **state}, Path(path), what)


def load_checkpoint(path: Path, key: str, label: str) -> dict | None:
    """The state saved at `path` under `key` (with "key" in it), or None: no file, an unreadable one, or one of
    another key; the last two are logged as `<label> <path>: ...; starting fresh`."""
    path = Path(path)
    if not path.exists():
        return None
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(ck, dict):
            raise TypeError(f"a {type(ck).__name__}, not a checkpoint dict")
    except Exception as e:
        first = str(e).splitlines()[0][:120] if str(e) else ""
        log(f"{label} {path}: unreadable checkpoint ({type(e).__name__}: {first}); starting fresh")
        return None
    if ck.get("key") != key:
        log(f"{label} {path}: made with other settings or data; starting fresh")
        return None
    return ck
