"""Counters and latency statistics the daemon reports (thread-safe, no I/O)."""

from __future__ import annotations

import math
import threading
from collections import deque
from dataclasses import dataclass, field

import numpy as np

# Since-start percentiles come from a log-spaced histogram: bounded memory however long the
# daemon runs, with about 2 % resolution from 0.01 ms to 100 s.
_BINS = np.geomspace(0.01, 1e5, 800)


@dataclass
class Counters:
    """Frame counters (the ``health`` reply's ``frames``)."""

    captured: int = 0
    processed: int = 0
    dropped: int = 0
    rejected: int = 0


class _Histogram:
    def __init__(self) -> None:
        self.counts = np.zeros(len(_BINS) + 1, dtype=np.int64)
        self.n = 0
        self.max = 0.0

    def add(self, ms: float) -> None:
        self.counts[int(np.searchsorted(_BINS, ms))] += 1
        self.n += 1
        self.max = max(self.max, ms)

    def quantile(self, q: float) -> float:
        """The upper edge of the bin holding quantile ``q``, never above the largest sample."""
        target = q * self.n
        idx = int(np.searchsorted(np.cumsum(self.counts), target))
        return min(float(_BINS[min(idx, len(_BINS) - 1)]), self.max)


@dataclass
class LatencyStats:
    """Per-stage and end-to-end latency: exact over the last ``window`` frames, binned since
    start."""

    window: int = 200
    _recent: dict[str, deque[float]] = field(default_factory=dict)
    _all: dict[str, _Histogram] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, sample: dict[str, float]) -> None:
        """Record one frame's milliseconds per stage."""
        with self._lock:
            for stage, ms in sample.items():
                if not math.isfinite(ms):
                    continue
                self._recent.setdefault(stage, deque(maxlen=self.window)).append(ms)
                self._all.setdefault(stage, _Histogram()).add(ms)

    def report(self) -> dict[str, dict[str, dict[str, float | int]]]:
        """``{"recent": {stage: {p50, p95, p99, max, n}}, "since_start": {...}}``."""
        with self._lock:
            recent = {}
            for stage, values in self._recent.items():
                a = np.array(values)
                recent[stage] = {
                    "p50": float(np.percentile(a, 50)),
                    "p95": float(np.percentile(a, 95)),
                    "p99": float(np.percentile(a, 99)),
                    "max": float(a.max()),
                    "n": len(a),
                }
            since = {
                stage: {
                    "p50": h.quantile(0.5),
                    "p95": h.quantile(0.95),
                    "p99": h.quantile(0.99),
                    "max": h.max,
                    "n": h.n,
                }
                for stage, h in self._all.items()
            }
        return {"recent": recent, "since_start": since}
