"""A dependency-free progress bar on stderr.

On a terminal it redraws one line (``label [#####.....] 5/10 3.1s``); when stderr is not a terminal (CI,
pipes) it prints one line when the step ends, so logs stay short.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import Self, TypeVar

T = TypeVar("T")

_ENABLED = True


def set_enabled(enabled: bool) -> None:
    global _ENABLED
    _ENABLED = enabled


class Progress:
    """``with Progress("prefill", total=20) as p: ... p.update()``."""

    def __init__(self, label: str, total: int | None = None, *, width: int = 28, stream=None):
        self.label, self.total, self.width = label, total, width
        self.stream = stream if stream is not None else sys.stderr
        self.n = 0
        self.t0 = time.perf_counter()
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last = 0.0

    def __enter__(self) -> Self:
        sys.stdout.flush()
        self._draw(force=True)
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(ok=exc_type is None)

    def update(self, n: int = 1, *, note: str | None = None) -> None:
        self.n += n
        self._draw(note=note)

    def _draw(self, *, force: bool = False, note: str | None = None) -> None:
        if not (_ENABLED and self.tty):
            return
        now = time.perf_counter()
        if not force and now - self._last < 0.1 and (self.total is None or self.n < self.total):
            return
        self._last = now
        dt = now - self.t0
        if self.total:
            frac = min(1.0, self.n / self.total)
            fill = round(frac * self.width)
            bar = f"[{'#' * fill}{'.' * (self.width - fill)}] {self.n}/{self.total}"
        else:
            bar = f"{self.n}"
        extra = f" {note}" if note else ""
        self.stream.write(f"\r  {self.label} {bar} {dt:5.1f}s{extra}\x1b[K")
        self.stream.flush()

    def close(self, *, ok: bool = True) -> None:
        if not _ENABLED:
            return
        dt = time.perf_counter() - self.t0
        status = "done" if ok else "failed"
        if self.tty:
            self.stream.write(f"\r  {self.label} {status} in {dt:.1f}s\x1b[K\n")
        else:
            self.stream.write(f"  {self.label} {status} in {dt:.1f}s\n")
        self.stream.flush()


def track[T](items: Iterable[T], label: str, total: int | None = None) -> Iterator[T]:
    """Iterate ``items`` with a progress bar."""
    if total is None:
        try:
            total = len(items)  # type: ignore[arg-type]
        except TypeError:
            total = None
    with Progress(label, total) as p:
        for it in items:
            yield it
            p.update()
