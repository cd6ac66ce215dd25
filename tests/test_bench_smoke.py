"""The benches on tiny configurations: their figures come from what they measured."""

from __future__ import annotations

from pathlib import Path

import pytest

from ringlocd.bench import accuracy, latency
from ringlocd.bench.matching import match_in_reach
from ringlocd.frames import Intrinsics, MarkerTruth
from ringlocd.modes import MODES
from ringlocd.pipeline.learned import OnnxDetector

pytestmark = pytest.mark.slow

ONE = [accuracy.Condition("smoke", rings=2, distractors=1, seed=3)]


def test_accuracy_figures_follow_what_was_located(tmp_path: Path) -> None:
    report = accuracy.run(2, tmp_path, progress=False, conditions=ONE)
    refined = report["summary"]["targets (tilt <= 35)"]["refined"]
    assert refined["truth_instances"] == 4 and refined["detected"] == 4
    assert refined["recall"] == 1.0 and refined["false_positives"] == 0
    assert (tmp_path / "accuracy.json").exists() and report["plots"]
    # A detector that proposes nothing (a threshold no score reaches): the same bench, the same
    # frames, and the recall it reports drops to zero with it.
    blind = accuracy.run(2, None, OnnxDetector(threshold=1.01), False, ONE)
    assert blind["summary"]["targets (tilt <= 35)"]["refined"]["recall"] == 0.0
    assert blind["summary"]["targets (tilt <= 35)"]["refined"]["detected"] == 0


@pytest.mark.parametrize("processes", [0, 1])
def test_latency_figures_are_the_stages_measured(processes: int) -> None:
    report = latency.run(3, progress=False, processes=processes)
    assert report["workers"] == 1  # the library's default; the CLI passes the daemon's
    assert report["processes"] == processes
    assert set(report["scenes"]) == {"1 ring", "4 rings"}
    for stages in report["scenes"].values():
        assert {"enhance", "detect", "fit", "register", "total"} <= set(stages)
        for s in stages.values():
            assert 0 <= s["p50"] <= s["p95"] <= s["p99"] <= s["max"]
        # A stage's figure is its work summed over the rings, which run side by side on the pool
        # (threads or processes) and the calling thread: each frame's wall time covers it once
        # per stream at most, so each quantile does too.
        streams = max(report["workers"], processes) + 1
        for q in ("p50", "max"):
            work = max(v[q] for k, v in stages.items() if k != "total")
            assert stages["total"][q] * streams >= work
    # More rings, more fitting work.
    assert report["scenes"]["4 rings"]["fit"]["p50"] > report["scenes"]["1 ring"]["fit"]["p50"]


def test_soak_bench_reports_the_frames_it_received(tmp_path: Path) -> None:
    from ringlocd.bench import daemon as soak

    report = soak.run(4, tmp_path, progress=False, paced_frames=3, timeout_s=300)
    for run, n in (("paced", 3), ("flat_out", 4)):
        r = report[run]
        assert r["frames"] == n and r["exit_code"] == 0, (run, r["exit_code"], r["stop_s"])
        e2e = r["end_to_end_ms"]
        assert 0 < e2e["p50"] <= e2e["max"]  # latencies of messages that arrived
    assert report["rss_mb"]["max"] is not None and report["rss_series"]
    assert (tmp_path / "daemon.json").exists()


def test_soak_counts_the_faults_it_injected_and_the_poses_it_checked() -> None:
    from ringlocd.bench import soak

    report = soak.run(12, progress=False, timeout_s=300)
    assert report["frames"] == 12 and not report["crashed"], report["log_tail"]
    assert report["exit_code"] == 0, (report["exit_code"], report["stop_s"], report["log_tail"])
    assert report["bad_poses"] == 0 and report["poses"] >= 12  # every pose checked against truth
    assert report["worst_pose_error_mm"] < soak.BAD_POSE_MM
    assert report["faults"].get("bad frame", 0) >= 1  # corrupt_every=9 struck at least once
    assert report["tracebacks"] == 0


def test_rings_the_modes_stereo_search_cannot_reach_are_counted_apart() -> None:
    # 880 px x 75 mm / 190 px = 347 mm on 800P; the 400P grid reaches half as near. The top face
    # (3 mm before the entry point along the normal) is what must be in reach.
    intr = Intrinsics(1280, 800, 880.0, 880.0, 639.5, 399.5, baseline_mm=75.0)
    face_on = (0.0, 0.0, -1.0)
    rings = (MarkerTruth((0.0, 0.0, 349.0), face_on), MarkerTruth((0.0, 0.0, 351.0), face_on))
    m, kept, nearer = match_in_reach((), rings, MODES["static_balance"], intr)
    assert kept == rings[1:] and nearer == 1 and m.of_truth == (None,)
    assert match_in_reach((), rings, MODES["dynamic_fast"], intr)[1:] == (rings, 0)
    no_baseline = Intrinsics(1280, 800, 880.0, 880.0, 639.5, 399.5)  # nothing known: all count
    assert match_in_reach((), rings, MODES["static_balance"], no_baseline)[1:] == (rings, 0)
