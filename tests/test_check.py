"""``ringlocd check``: the first-day check, on the simulator, a take and the OAK driver's fake."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from ringlocd.check import check_camera, pair_item, passed
from ringlocd.cli import main as cli_main
from ringlocd.drivers.oak.camera import OakCamera
from ringlocd.modes import MODES

from .conftest import SIM_URL
from .fakes.fake_depthai import FakeControlQueue, FakeOak, FakeStereo

CUBIC = cv2.INTER_CUBIC
LINES = {"usb", "calibration", "temperature", "light switch", "intrinsics", "baseline",
         "depth size", "depth fill", "depth range", "depth grid", "ir pair", "rate",
         "clock drift", "exposure"}  # fmt: skip


def _run(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, dict]:  # type: ignore[type-arg]
    rc = cli_main(["check", *args, "--json"])
    return rc, json.loads(capsys.readouterr().out)


def test_check_passes_on_the_simulator_and_says_what_it_cannot_know(
    capsys: pytest.CaptureFixture[str],
) -> None:
    rc, doc = _run(capsys, "--source", SIM_URL, "--mode", "static_fast", "--frames", "3")
    assert rc == 0 and doc["passed"]
    lines = {i["name"]: i for i in doc["items"]}
    assert set(lines) == LINES
    assert lines["usb"]["status"] == "n/a" and "not a USB device" in lines["usb"]["reason"]
    assert lines["intrinsics"]["value"]["source"] == "simulator"
    assert lines["baseline"]["status"] == "pass" and lines["baseline"]["value"] == 75.0
    assert lines["depth fill"]["status"] == "pass" and lines["depth fill"]["value"] >= 0.8
    assert lines["rate"]["status"] == "pass"  # virtual time keeps to the mode table
    assert lines["exposure"]["status"] == "pass" and lines["exposure"]["value"]["had"] == 0.5
    # Depth rendered without a matcher comes without the pair it would have been matched from.
    assert lines["ir pair"]["status"] == "n/a" and "stated bias" in lines["ir pair"]["reason"]


def test_check_on_a_take_reads_what_was_recorded(
    capsys: pytest.CaptureFixture[str], sim_take: Path
) -> None:
    rc, doc = _run(capsys, "--source", str(sim_take), "--mode", "static_fast", "--frames", "2")
    lines = {i["name"]: i for i in doc["items"]}
    assert lines["intrinsics"]["value"]["source"] == "simulator"  # camera.json keeps it
    assert lines["light switch"]["status"] == "n/a"
    assert lines["exposure"]["status"] == "n/a"  # a take keeps what it recorded
    assert rc == (0 if doc["passed"] else 1)


def test_a_camera_that_cannot_open_fails_the_check(capsys: pytest.CaptureFixture[str]) -> None:
    # The real depthai backend: no device of that id is attached (none at all in CI).
    rc, doc = _run(capsys, "--source", "oak://NOPE", "--mode", "static_fast")
    assert rc == 1 and not doc["passed"]
    assert doc["items"][0]["name"] == "open" and "oak://NOPE" in doc["items"][0]["reason"]


def test_check_of_every_mode_on_the_oak_driver() -> None:
    items = check_camera(
        OakCamera("oak://", backend=FakeOak().backend()), list(MODES.values()), 2, progress=False
    )
    # The rate depends on how fast this host makes the fake's frames: measured, not judged here.
    judged = [i for i in items if i.name != "rate"]
    assert passed(judged), [i for i in judged if i.status != "pass"]
    assert all(i.value > 0 for i in items if i.name == "rate")
    assert {i.mode for i in items} == set(MODES)
    switch = [i for i in items if i.name == "light switch" and i.status == "pass"]
    assert len(switch) == len(MODES) - 1  # every two-step mode measured it; oneshot has none
    grid = {i.mode: i for i in items if i.name == "depth grid"}
    assert {m: i.status for m, i in grid.items()} == {
        m.name: "pass" if m.depth_frames == 1 else "n/a" for m in MODES.values()
    }
    for pair in (i for i in items if i.name == "ir pair"):
        assert pair.value["agree"] == 1.0 and abs(pair.value["rows_px"]) < 0.1, pair
    # 400 mm on 800P is in extended disparity's range, and the fake fills in every step there.
    assert 0.3 < grid["oneshot"].value["odd"] < 0.7 and grid["dynamic_fast"].value["odd"] is None


def test_the_ir_pair_line_sees_a_stale_rectification() -> None:
    # The right view's rows 0.8 px (of 800P) off the left's: a calibration a knock has spoiled.
    # 800P modes match on that grid (fail); 400P on half of it, 0.4 px there (warn).
    items = check_camera(
        OakCamera("oak://", backend=FakeOak(rectify_rows_px=0.8).backend()),
        [MODES["static_fast"], MODES["dynamic_fast"]],
        1,
        progress=False,
    )
    pair = {i.mode: i for i in items if i.name == "ir pair"}
    assert pair["static_fast"].status == "fail" and "recalibrate" in pair["static_fast"].reason
    assert abs(pair["static_fast"].value["rows_px"] - 0.8) < 0.1
    assert pair["dynamic_fast"].status == "warn"
    assert abs(pair["dynamic_fast"].value["rows_px"] - 0.4) < 0.1


def test_the_ir_pair_line_reads_sub_pixel_offsets_and_fails_views_that_are_not_the_depths() -> None:
    """Offsets of a tenth to nine tenths of a pixel read as they are (phase correlation's own
    peak read half a pixel as 0.1-0.5 here); swapped or mirrored views (v2 mirrored the
    rectified images by default) have almost no tile agree with the depth, so the line fails
    instead of reading their median."""
    mode = MODES["static_fast"]
    with OakCamera("oak://", backend=FakeOak().backend()) as cam:
        _, depth = cam.acquire(mode)
        intr = cam.intrinsics
    assert depth.pair is not None
    left, right = depth.pair
    base = pair_item(mode, depth, intr)
    assert base.status == "pass"
    size = right.shape[::-1]
    for s in (0.1, 0.3, 0.5, 0.7, 0.9):
        # Rows down by s; content left by s, so the disparity x_left - x_right grows by s.
        rows = cv2.warpAffine(right, np.float32([[1, 0, 0], [0, 1, s]]), size, flags=CUBIC)
        cols = cv2.warpAffine(right, np.float32([[1, 0, -s], [0, 1, 0]]), size, flags=CUBIC)
        read_rows = pair_item(mode, replace(depth, pair=(left, rows)), intr).value["rows_px"]
        read_cols = pair_item(mode, replace(depth, pair=(left, cols)), intr).value["disparity_px"]
        assert abs(read_rows - base.value["rows_px"] - s) < 0.02, (s, read_rows)
        assert abs(read_cols - base.value["disparity_px"] - s) < 0.05, (s, read_cols)
    for views in ((right, left), (left, np.ascontiguousarray(right[:, ::-1]))):
        item = pair_item(mode, replace(depth, pair=views), intr)
        assert item.status == "fail" and item.value["agree"] < 0.5
        assert "swapped, mirrored" in item.reason


def test_check_warns_where_the_calibration_holds_no_stereo_baseline() -> None:
    oak = FakeOak(calibrated_baseline=False)
    items = check_camera(
        OakCamera("oak://", backend=oak.backend()), [MODES["static_fast"]], 2, progress=False
    )
    line = next(i for i in items if i.name == "baseline")
    assert line.status == "warn" and "disparity steps are not stated" in line.reason
    assert not passed(items)


def test_check_warns_where_the_depth_is_off_the_stated_disparity_grid(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # A driver that leaves depthai to divide by the board design's 75 mm while the calibration
    # says 75.1: one frame's depths no longer sit on the grid the driver states.
    monkeypatch.setattr(FakeStereo, "setDisparityToDepthUseSpecTranslation", lambda s, on: None)
    items = check_camera(
        OakCamera("oak://", backend=FakeOak().backend()), [MODES["dynamic_fast"]], 2, progress=False
    )
    line = next(i for i in items if i.name == "depth grid")
    assert line.status == "warn" and line.value["on_grid"] < 0.5
    assert "another baseline" in line.reason


def test_check_fails_a_camera_whose_exposure_does_not_change(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A device that drops exposure controls and whose frames carry no exposure metadata: the
    driver can only label the frames as asked, and the check sees the image did not darken."""
    monkeypatch.setattr(FakeControlQueue, "send", lambda self, ctrl: None)
    oak = FakeOak(exposure_metadata=False)
    items = check_camera(
        OakCamera("oak://", backend=oak.backend()), [MODES["static_fast"]], 2, progress=False
    )
    exposure = next(i for i in items if i.name == "exposure")
    assert exposure.status == "fail" and exposure.value["had"] == 0.5
    assert "the gray mean is 100% of x1's" in exposure.reason
    assert not passed(items)


def test_check_names_a_slow_link_a_hot_chip_and_a_late_light() -> None:
    oak = FakeOak(speed="HIGH", temperature_c=88.0, light_delay_s=0.12)
    items = check_camera(
        OakCamera("oak://", backend=oak.backend()), [MODES["static_fast"]], 2, progress=False
    )
    status = {i.name: i.status for i in items}
    assert status["usb"] == "warn" and status["temperature"] == "warn"
    assert status["light switch"] == "fail"  # 120 ms is more than the 2 frames the driver waits
    assert not passed(items)


def test_check_fails_a_device_that_ignores_the_depth_unit_asked_of_it() -> None:
    # Firmware that sends whole millimetres although the driver asked for 1/8 mm: the scene,
    # 400 mm away, reads 50 mm, nearer than the stereo pair can measure.
    items = check_camera(
        OakCamera("oak://", backend=FakeOak(custom_depth_unit=False).backend()),
        [MODES["static_fast"]],
        2,
        progress=False,
    )
    (line,) = [i for i in items if i.name == "depth range"]
    assert line.status == "fail" and line.value == 50.0 and "depth unit" in line.reason
    good = check_camera(
        OakCamera("oak://", backend=FakeOak().backend()), [MODES["static_fast"]], 2, progress=False
    )
    (line,) = [i for i in good if i.name == "depth range"]
    assert line.status == "pass" and abs(line.value - 400.0) < 1.0
