"""A small progress bar for long CLI work (records, benches, training), written to stderr.

On a terminal it redraws one line; elsewhere (CI logs, journald) it prints a line every 10 %.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import TextIO, TypeVar

T = TypeVar("T")


class Progress:
    """``bar = Progress(total, "label")``, then ``bar.update()`` per item (or ``bar.iterate``)."""

    def __init__(
        self, total: int, label: str, stream: TextIO | None = None, enabled: bool = True
    ) -> None:
        self.total = max(int(total), 1)
        self.label = label
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.done = 0
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last_decile = -1
        self._start = time.monotonic()

    def update(self, n: int = 1) -> None:
        """Count ``n`` more items done and redraw."""
        self.done += n
        if self.enabled:
            self._draw()

    def iterate(self, items: Iterable[T]) -> Iterator[T]:
        """Yield ``items``, counting each one once it has been processed."""
        for item in items:
            yield item
            self.update()

    def _draw(self) -> None:
        elapsed = time.monotonic() - self._start
        rate = self.done / elapsed if elapsed > 0 else 0.0
        left = (self.total - self.done) / rate if rate > 0 else 0.0
        frac = min(self.done / self.total, 1.0)
        if self._tty:
            bar = "#" * int(frac * 30)
            self.stream.write(
                f"\r{self.label} [{bar:<30}] {self.done}/{self.total} "
                f"{rate:5.2f}/s {left:5.0f}s left "
            )
            if self.done >= self.total:
                self.stream.write("\n")
        else:
            decile = int(frac * 10)
            if decile == self._last_decile:
                return
            self._last_decile = decile
            self.stream.write(
                f"{self.label}: {self.done}/{self.total} ({frac:.0%}), "
                f"{rate:.2f}/s, {left:.0f}s left\n"
            )
        self.stream.flush()
