"""A small terminal progress bar for long work (dataset writing, model builds, enrolment)."""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import TextIO, TypeVar

T = TypeVar("T")


class Progress:
    """Counts work done and redraws one line on a terminal; prints nothing when quiet.

    On a non-terminal stream (CI logs, pipes) it writes at most one line per 10 % so logs stay short.
    """

    def __init__(self, total: int | None, label: str, stream: TextIO | None = None,
                 quiet: bool = False):
        self.total = total
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.quiet = quiet
        self.done = 0
        self._start = time.monotonic()
        self._last_draw = 0.0
        self._last_decile = -1
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def advance(self, n: int = 1) -> None:
        self.done += n
        self._draw(final=False)

    def close(self) -> None:
        self._draw(final=True)
        if not self.quiet and self._tty:
            self.stream.write("\n")
            self.stream.flush()

    def _line(self) -> str:
        elapsed = time.monotonic() - self._start
        if self.total:
            frac = min(1.0, self.done / self.total)
            filled = int(round(28 * frac))
            bar = "#" * filled + "-" * (28 - filled)
            eta = elapsed / frac - elapsed if frac > 0 else 0.0
            return (f"{self.label} [{bar}] {self.done}/{self.total} "
                    f"{elapsed:5.1f}s elapsed, {eta:5.1f}s left")
        return f"{self.label} {self.done} done, {elapsed:5.1f}s"

    def _draw(self, final: bool) -> None:
        if self.quiet:
            return
        now = time.monotonic()
        if self._tty:
            if final or now - self._last_draw > 0.1:
                self.stream.write("\r" + self._line())
                self.stream.flush()
                self._last_draw = now
            return
        decile = int(10 * self.done / self.total) if self.total else -1
        if final or decile > self._last_decile:
            self._last_decile = decile
            self.stream.write(self._line() + "\n")
            self.stream.flush()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def track(items: Iterable[T], label: str, total: int | None = None,
          quiet: bool = False) -> Iterator[T]:
    """Yield from ``items`` while showing a progress bar."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    with Progress(total, label, quiet=quiet) as bar:
        for item in items:
            yield item
            bar.advance()
