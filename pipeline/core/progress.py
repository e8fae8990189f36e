"""Progress that is visible everywhere: a live bar on a terminal, periodic plain log lines otherwise.

Under `dvc repro` and in CI stderr is not a TTY and rich draws nothing, so we print a line every
`every_s` seconds (and at the end) instead.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")


def _is_tty() -> bool:
    if os.environ.get("OPENGAFF_PLAIN_PROGRESS"):
        return False
    return sys.stderr.isatty()


def log(msg: str) -> None:
    """One plain line on stderr (stdout stays clean for machine-readable output)."""
    print(msg, file=sys.stderr, flush=True)


class Progress:
    """A counter with a description; `update(n, **fields)` advances it, `close()` prints the final line."""

    def __init__(self, total: int | None, desc: str, every_s: float = 10.0, unit: str = "it"):
        self.total, self.desc, self.every_s, self.unit = total, desc, every_s, unit
        self.n = 0
        self.fields: dict[str, object] = {}
        self.t0 = self._last = time.monotonic()
        self._bar = None
        if _is_tty():
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn
            from rich.progress import Progress as RichProgress

            self._bar = RichProgress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                     TimeElapsedColumn(), TimeRemainingColumn(), TextColumn("{task.fields[info]}"),
                                     console=Console(stderr=True), transient=False)
            self._bar.start()
            self._task = self._bar.add_task(desc, total=total, info="")

    def _info(self) -> str:
        return " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in self.fields.items())

    def update(self, n: int = 1, **fields: object) -> None:
        self.n += n
        self.fields.update(fields)
        if self._bar is not None:
            self._bar.update(self._task, advance=n, info=self._info())
            return
        now = time.monotonic()
        if now - self._last >= self.every_s:
            self._last = now
            self._line()

    def _line(self, final: bool = False) -> None:
        el = time.monotonic() - self.t0
        tot = f"/{self.total}" if self.total else ""
        pct = f" ({100.0 * self.n / self.total:.0f}%)" if self.total else ""
        eta = ""
        if self.total and self.n and not final:
            eta = f" eta {el / self.n * (self.total - self.n):.0f}s"
        log(f"[{self.desc}] {self.n}{tot} {self.unit}{pct} {el:.1f}s{eta} {self._info()}".rstrip())

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None
        else:
            self._line(final=True)

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is not None and self._bar is None:  # failing: the error line is the only thing to say
            return
        self.close()


def track(items: Iterable[T], desc: str, total: int | None = None, every_s: float = 10.0) -> Iterator[T]:
    """Iterate with progress (see `Progress`)."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    with Progress(total, desc, every_s=every_s) as p:
        for x in items:
            yield x
            p.update(1)
