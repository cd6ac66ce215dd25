"""A small progress bar for long CLI work (records, benches, training), written to stderr.

On a terminal it redraws one line; elsewhere (CI logs, journald) it prints a line every 10 %.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import Generic, TextIO, TypeVar

T = TypeVar("T")


class Progress(Generic[T]):
    """``for x in Progress(items, total, "label"):`` shows done/total, rate and time left."""

    def __init__(
        self,
        items: Iterable[T],
        total: int,
        label: str,
        stream: TextIO | None = None,
        enabled: bool = True,
    ) -> None:
        self.items = items
        self.total = max(int(total), 1)
        self.label = label
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last_decile = -1

    def _draw(self, done: int, start: float) -> None:
        elapsed = time.monotonic() - start
        rate = done / elapsed if elapsed > 0 else 0.0
        left = (self.total - done) / rate if rate > 0 else 0.0
        frac = done / self.total
        if self._tty:
            bar = "#" * int(frac * 30)
            self.stream.write(
                f"\r{self.label} [{bar:<30}] {done}/{self.total} {rate:5.2f}/s {left:5.0f}s left "
            )
            if done >= self.total:
                self.stream.write("\n")
        else:
            decile = int(frac * 10)
            if decile == self._last_decile:
                return
            self._last_decile = decile
            self.stream.write(
                f"{self.label}: {done}/{self.total} ({frac:.0%}), {rate:.2f}/s, {left:.0f}s left\n"
            )
        self.stream.flush()

    def __iter__(self) -> Iterator[T]:
        start = time.monotonic()
        for done, item in enumerate(self.items, start=1):
            yield item
            if self.enabled:
                self._draw(done, start)
