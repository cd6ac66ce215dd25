"""Injectable clocks, so drivers keep to mode times in production and tests run on virtual time."""

from __future__ import annotations

import threading
import time
from typing import Protocol


class Clock(Protocol):
    """What a driver needs of time: a CLOCK_REALTIME stamp and a way to wait."""

    def now_ns(self) -> int:
        """Wall-clock time (CLOCK_REALTIME) in nanoseconds."""
        ...

    def monotonic(self) -> float:
        """Seconds on a clock that never goes backwards, for deadlines."""
        ...

    def sleep(self, seconds: float) -> None:
        """Wait ``seconds`` (non-positive waits return at once)."""
        ...


class SystemClock:
    """The real clocks of the host."""

    def now_ns(self) -> int:
        return time.time_ns()

    def monotonic(self) -> float:
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)


class InterruptibleClock(SystemClock):
    """The host clocks, with sleeps that end early once ``stop`` is set (a fast, clean shutdown)."""

    def __init__(self, stop: threading.Event) -> None:
        self._stop = stop

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            self._stop.wait(seconds)


class VirtualClock:
    """A clock that advances only when slept on: captures take their mode time instantly."""

    def __init__(self, start_ns: int = 1_767_225_600_000_000_000) -> None:
        # Default start: 2026-01-01T00:00:00Z, so stamps look like real CLOCK_REALTIME values.
        self._ns = int(start_ns)
        self._start = int(start_ns)

    def now_ns(self) -> int:
        return self._ns

    def monotonic(self) -> float:
        return (self._ns - self._start) / 1e9

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            self._ns += round(seconds * 1e9)
