"""The daemon's Health part, in process: no Zenoh, no threads, a clock the test turns."""

from __future__ import annotations

import logging

import pytest

from ringlocd.service import health as health_module
from ringlocd.service.health import CameraView, Health


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def clock() -> Clock:
    return Clock()


@pytest.fixture
def health(clock: Clock) -> Health:
    h = Health(clock=clock)
    h.camera(CameraView(online=True, intrinsics={"width": 1280}))
    return h


def test_a_frame_error_degrades_until_it_is_old_then_ok(health: Health, clock: Clock) -> None:
    health.settle()
    assert health.state == "ok"
    health.error("bad frame", ValueError("depth frame 7 has no valid pixel"))
    health.settle()
    snap = health.snapshot(cycle_s=1.0)
    assert snap["state"] == "degraded"
    assert snap["reason"] == "bad frame: depth frame 7 has no valid pixel"
    assert snap["faults"] == {"bad frame": 1} and snap["frames"]["errors"] == 1
    clock.t += health_module.DEGRADED_FOR_S + 0.1
    health.beat("acquire")
    health.beat("process")
    health.settle()
    assert health.state == "ok" and health.snapshot(1.0)["reason"] == ""


def test_a_frame_in_processing_does_not_bring_an_offline_camera_back(health: Health) -> None:
    health.camera(CameraView(online=False))
    health.set_state("camera_offline", "unplugged")
    health.settle()  # the processing thread finishing a frame from before the unplug
    assert health.state == "camera_offline"
    health.camera(CameraView(online=True, ended=True))
    health.settle()
    assert health.state == "camera_offline"  # a take that ended stays offline


def test_nothing_leaves_stopping(health: Health) -> None:
    health.set_state("stopping", "signal")
    health.set_state("ok")
    assert health.status_line() == "stopping: signal"


def test_a_fault_kind_is_logged_once_per_interval_and_counted_in_full(
    health: Health, clock: Clock, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="ringlocd.service.health")
    for i in range(30):
        health.error("bad frame", ValueError(f"frame {i}"))
    assert len(caplog.records) == 1
    clock.t += health_module.LOG_EVERY_S
    health.error("bad frame", ValueError("frame 30"))
    assert len(caplog.records) == 2 and "(+29 more since)" in caplog.records[1].getMessage()
    assert health.snapshot(1.0)["faults"] == {"bad frame": 31}


def test_a_silent_loop_is_stalled_after_three_cycles_or_five_seconds(
    health: Health, clock: Clock
) -> None:
    health.set_state("ok")
    health.beat("acquire")
    health.beat("process")
    clock.t += 4.0
    assert health.stalled(cycle_s=2.4) is None  # 3 cycles of static_quality: 7.2 s
    health.beat("process")
    clock.t += 4.0
    assert health.stalled(cycle_s=2.4) == "acquire loop stalled for 8.0 s"
    snap = health.snapshot(cycle_s=2.4)
    assert snap["state"] == "degraded" and snap["reason"].startswith("acquire loop stalled")
    assert health.state == "ok"  # the stall is a reading, not a state change
    assert health.oldest_beat_s() == pytest.approx(8.0)


def test_counters_add_up(health: Health) -> None:
    health.count(captured=3)
    health.count(processed=2, rejected=5)
    health.count(dropped=1)
    assert health.snapshot(1.0)["frames"] == {
        "captured": 3,
        "processed": 2,
        "dropped": 1,
        "rejected": 5,
        "errors": 0,
    }
