"""The latency statistics the daemon reports, against a series whose percentiles are known."""

from __future__ import annotations

import math

import numpy as np

from ringlocd.service.stats import LatencyStats


def test_recent_percentiles_are_exact_and_since_start_within_the_bins() -> None:
    stats = LatencyStats(window=100)
    for ms in range(1, 1001):  # 1, 2, ..., 1000 ms
        stats.add({"total": float(ms), "fit": math.nan})  # non-finite samples are not counted
    report = stats.report()
    recent = report["recent"]["total"]
    # The window holds the last 100 samples, 901..1000: linear-interpolated percentiles.
    assert recent == {"p50": 950.5, "p95": 995.05, "p99": 999.01, "max": 1000.0, "n": 100}
    since = report["since_start"]["total"]
    assert since["n"] == 1000 and since["max"] == 1000.0
    # A log-spaced histogram: each quantile is the upper edge of its bin, at most ~2 % above.
    for q, exact in (("p50", 500.0), ("p95", 950.0), ("p99", 990.0)):
        assert exact <= since[q] <= exact * 1.021, (q, since[q])
    assert "fit" not in report["recent"] and "fit" not in report["since_start"]


def test_a_since_start_quantile_never_exceeds_the_largest_sample() -> None:
    stats = LatencyStats()
    stats.add({"end_to_end": 132.051})  # one sample: every quantile is that sample's bin
    since = stats.report()["since_start"]["end_to_end"]
    assert since["p50"] == since["p99"] == since["max"] == 132.051


def test_the_window_forgets_and_since_start_does_not() -> None:
    stats = LatencyStats(window=10)
    for _ in range(50):
        stats.add({"end_to_end": 100.0})
    for _ in range(10):
        stats.add({"end_to_end": 10.0})
    report = stats.report()
    assert report["recent"]["end_to_end"]["max"] == 10.0  # the slow frames left the window
    assert report["since_start"]["end_to_end"]["max"] == 100.0
    assert report["since_start"]["end_to_end"]["p50"] == 100.0  # the bin's edge, held to max
    assert np.isclose(report["since_start"]["end_to_end"]["n"], 60)
