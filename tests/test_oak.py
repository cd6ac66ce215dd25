"""The OAK-D Pro driver's logic through two fakes: one at the depthai boundary, one under pyusb."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import replace

import depthai as dai
import numpy as np
import pytest
import zenoh

from ringlocd.cli import main as cli_main
from ringlocd.drivers import camera_for_url
from ringlocd.drivers.oak import camera as oak_camera
from ringlocd.drivers.oak import depthai_backend
from ringlocd.drivers.oak import settings as oak_settings
from ringlocd.drivers.oak.backend import RawFrame
from ringlocd.drivers.oak.camera import OakCamera, average_depth
from ringlocd.drivers.oak.depthai_backend import prepare_pipeline
from ringlocd.drivers.oak.settings import DEPTH_UNITS_PER_M, gray_iso, stream_settings
from ringlocd.drivers.oak.usb import list_cameras, port_path, reset
from ringlocd.errors import BadFrame, CameraUnavailable, CaptureTimeout, ConfigError
from ringlocd.modes import MODES, REFERENCE_EXPOSURE_US, REFERENCE_ISO

from .conftest import camera_attached
from .daemon_util import client, endpoint, free_port, get_json
from .fakes.fake_depthai import (
    FLOOD_PX,
    PROJECTOR_PX,
    SCENE_MM,
    SEQUENCE_PX,
    FakeOak,
    FakeStereo,
)
from .fakes.fake_usb import FakeUsbBackend, FakeUsbDevice


def test_gray_and_depth_get_only_frames_exposed_under_their_own_light() -> None:
    oak = FakeOak()
    with OakCamera("oak://", backend=oak.backend()) as cam:
        for name in ("static_fast", "dynamic_fast"):
            mode = MODES[name]
            gray = cam.capture_gray(mode)
            assert gray.image[PROJECTOR_PX] == 0  # projector off for the gray image ...
            assert gray.image[FLOOD_PX] == round(100 * mode.flood)  # ... and the flood on
            depth = cam.capture_depth(mode)
            assert depth.depth.shape == (800, 1280)
            assert (depth.depth[100:] > 0).mean() > 0.95  # projector-lit frames only
            mm = depth.depth[100:] * cam.intrinsics.mm_per_unit()
            assert np.all(np.abs(mm - SCENE_MM) <= 3)
        one_gray, one_depth = cam.capture_oneshot("oneshot")
        assert one_gray.image[PROJECTOR_PX] == 255  # oneshot: the dots are on the gray image
        assert one_gray.seq == one_depth.seq and one_gray.stamp_ns == one_depth.stamp_ns
        assert cam.discarded > 0  # frames in flight at a switch were dropped, not used
    calls = [c for dev in oak.devices for c in dev.illumination_calls]
    assert calls[:2] == [(0.0, 1.0), (1.0, 0.0)]  # gray: flood only; depth: projector only


def test_oneshot_pairs_meet_on_one_exposure_however_slow_the_host() -> None:
    # The fake makes each frame when it is read, so reading the stale frames costs real time,
    # as a loaded host does: the gray queue may have dropped the depth frame's match by then.
    with OakCamera("oak://", backend=FakeOak().backend()) as cam:
        for _ in range(4):
            gray, depth = cam.capture_oneshot("oneshot")
            assert gray.seq == depth.seq and gray.image[PROJECTOR_PX] == 255


def _row_shift(left: np.ndarray, right: np.ndarray, search: range) -> int:
    """The shift along the rows that best lays ``right`` over ``left`` (px)."""
    a, b = (img[100:700].astype(np.float64) - img[100:700].mean() for img in (left, right))
    return max(search, key=lambda d: float((a[:, d:] * b[:, : b.shape[1] - d]).mean()))


def test_each_depth_frame_carries_the_ir_pair_of_its_own_exposures() -> None:
    # The pipeline measures each ring's face on the pair (pipeline/pair.py), so it must be the
    # projector-lit pair the depth was matched from, registered as the device rectified it. The
    # fake's right queue loses every third frame and numbers its frames one off the others', and
    # its depth queue loses every fifth.
    assert {"rectifiedLeft", "rectifiedRight", "depth"} <= set(dir(dai.node.StereoDepth))
    oak = FakeOak(drop_right_every=3, right_sequence_offset=1, drop_depth_every=5)
    with OakCamera("oak://", backend=oak.backend()) as cam:
        for name in ("static_quality", "dynamic_fast", "oneshot"):  # 8 frames; 400P; one shot
            mode = MODES[name]
            gray, depth = cam.acquire(mode)
            assert depth.pair is not None
            left, right = depth.pair
            assert left.shape == right.shape == (800, 1280) and left.dtype == np.float32
            assert left[PROJECTOR_PX] == 255  # the depth step's light ...
            assert left[FLOOD_PX] == (100 * mode.flood if mode.oneshot else 0)
            assert left[SEQUENCE_PX] == right[SEQUENCE_PX]  # ... and the same exposures
            intr = cam.intrinsics
            disparity = intr.fx * intr.baseline_mm / SCENE_MM  # the plane's, 165.2 px at 800P
            assert abs(_row_shift(left, right, range(150, 180)) - disparity) < 0.5
            if mode.oneshot:
                assert np.array_equal(left, gray.image)  # one exposure: the gray is the left
        assert oak.lost["right"] > 0 and oak.lost["depth"] > 0  # both habits were met
        assert cam.discarded > 0


def test_frames_of_an_exposure_whose_depth_was_lost_are_passed_and_counted() -> None:
    # One stream read for the exposures its depth frames name: a frame of a later exposure is
    # held for it, one of an exposure whose depth the depth queue lost is read past, counted.
    period = 1 / 30
    frames = iter(
        RawFrame(np.zeros((2, 2), np.uint8), k, k * period, k * period, 100.0 + k * period)
        for k in range(10)
    )
    stream = oak_camera._InOrder(lambda: next(frames), 0.25 * period)
    assert stream.at(100.0).sequence == 0  # type: ignore[union-attr]
    assert stream.at(100.0 + 3 * period + 1e-5).sequence == 3  # type: ignore[union-attr]
    assert stream.passed == 2  # exposures 1 and 2: their depth frames never came
    assert stream.at(100.0 + 3.5 * period) is None  # no frame of that exposure: held, not lost
    assert stream.at(100.0 + 4 * period).sequence == 4  # type: ignore[union-attr]
    assert stream.passed == 2


def test_a_rectified_view_of_another_size_is_a_bad_frame_that_names_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # A right view cropped to 1280x720 (another rectification's output size): the pair is
    # refused with the stream, the frame and both sizes named, and the next capture works.
    image = FakeStereo.image

    def cropped(self: FakeStereo, stream: str, *args: float) -> np.ndarray:
        out = image(self, stream, *args)  # type: ignore[arg-type]
        return out[:720] if stream == "right" else out

    with OakCamera("oak://", backend=FakeOak().backend()) as cam:
        monkeypatch.setattr(FakeStereo, "image", cropped)
        with pytest.raises(BadFrame, match=r"rectified-right frame \d+ is 1280x720, expected"):
            cam.capture_depth("static_fast")
        monkeypatch.setattr(FakeStereo, "image", image)
        assert cam.capture_depth("static_fast").pair is not None


def test_without_settle_frames_the_light_delay_spoils_the_gray_image(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # The fake's emitters change 40 ms late, like a real LED driver: the settle wait is needed.
    monkeypatch.setattr(oak_camera, "SETTLE_FRAMES", 0)
    spoiled = 0
    with OakCamera("oak://", backend=FakeOak(light_delay_s=0.04).backend()) as cam:
        for _ in range(3):
            cam.capture_depth("static_fast")  # projector on ...
            spoiled += int(
                cam.capture_gray("static_fast").image[PROJECTOR_PX] == 255
            )  # ... still on?
    assert spoiled > 0


def test_v3_settings_reach_depthai_as_meant() -> None:
    """Each fix of issue 12, on depthai's own config objects inside the running driver."""
    assert dai.StereoDepthConfig().getConfidenceThreshold() == 55  # v3's scale: keep over 55
    oak = FakeOak()
    with OakCamera("oak://", backend=oak.backend()) as cam:
        for name in MODES:
            cam.acquire(name)
            pipeline = oak.devices[-1].pipeline
            assert pipeline is not None and pipeline.stereo is not None
            cfg = pipeline.stereo.initialConfig
            assert cfg.getConfidenceThreshold() == stream_settings(MODES[name]).confidence <= 55
            assert cfg.postProcessing.decimationFilter.decimationFactor == 1  # over the preset
            assert not cfg.postProcessing.temporalFilter.enable
            control = cfg.algorithmControl  # 1/8 mm, and nothing beyond the range cap
            assert control.depthUnit == dai.StereoDepthConfig.AlgorithmControl.DepthUnit.CUSTOM
            assert control.customDepthUnitMultiplier == DEPTH_UNITS_PER_M
            assert cfg.postProcessing.thresholdFilter.maxRange == 32000  # 4 m in 1/8 mm
            assert pipeline.stereo.aligned  # RECTIFIED_LEFT, not the CAM_B socket
            assert pipeline.getAutoCalibrationMode() == dai.Pipeline.AutoCalibrationMode.OFF
            assert oak.devices[-1].max_reconnection_attempts == 0
            preset = MODES[name].stereo_preset
            assert preset in dai.node.StereoDepth.PresetMode.__members__
            assert not preset.startswith("FAST_")  # deprecated in v3
    assert oak.calibration_writes == 0 and oak.connects >= 3


def _lit_level(oak: FakeOak, mode: str) -> float:
    """The mean gray level below the fake's black strip, in ``mode``."""
    with OakCamera("oak://", backend=oak.backend()) as cam:
        image = cam.capture_gray(mode).image
    return float(image[image.shape[0] // 10 :].mean())


def test_every_mode_exposes_the_gray_image_as_brightly(monkeypatch: pytest.MonkeyPatch) -> None:
    """The ISO makes up each mode's shorter exposure, on depthai's own CameraControl; the fake's
    sensor, whose level goes with exposure x ISO, shows every mode alike. At one fixed ISO the
    2000 us of dynamic_fast would show the flood at a quarter of its level."""
    levels = {}
    for name, mode in MODES.items():
        oak = FakeOak()
        levels[name] = _lit_level(oak, name)
        control = oak.devices[-1].pipeline.cameras[0].initialControl  # type: ignore[union-attr]
        assert control.getExposureTime().total_seconds() * 1e6 == mode.gray_exposure_us
        assert control.getSensitivity() == gray_iso(mode)
        assert control.getSensitivity() * mode.gray_exposure_us == pytest.approx(
            REFERENCE_ISO * REFERENCE_EXPOSURE_US, rel=0.01
        )
    full_flood = [levels[n] for n, m in MODES.items() if m.flood == 1.0]  # oneshot dims it
    assert len(full_flood) == 5 and max(full_flood) - min(full_flood) < 2.0, levels
    monkeypatch.setattr(oak_settings, "gray_iso", lambda mode: REFERENCE_ISO)
    fixed = _lit_level(FakeOak(), "dynamic_fast")
    assert fixed < levels["dynamic_fast"] - 60  # the flood's 120 DN, cut to 30


def test_an_exposure_change_counts_only_from_frames_that_show_it() -> None:
    """set_exposure reaches both mono cameras on depthai's own CameraControl, darker by time and
    brighter by gain; the sensor takes it 0.1 s late (three frames, more than the two a light
    switch waits), and the driver keeps only frames whose metadata shows it."""
    oak = FakeOak(control_delay_s=0.1)
    with OakCamera("oak://", backend=oak.backend()) as cam:
        nominal = cam.capture_gray("static_balance")
        assert cam.set_exposure(0.5) == 0.5
        darker = cam.capture_gray("static_balance")
        cameras = oak.devices[-1].pipeline.cameras  # type: ignore[union-attr]
        assert len(cameras) == 2
        for camera in cameras:
            (_, ctrl), *_ = camera.controls
            assert (ctrl.getExposureTime().total_seconds() * 1e6, ctrl.getSensitivity()) == (
                4000,
                REFERENCE_ISO,
            )
        assert (nominal.exposure, darker.exposure) == (1.0, 0.5)
        lit = float(nominal.image[80:].mean()) - 39.5  # the fake's unlit level is 20..59
        assert float(darker.image[80:].mean()) - 39.5 == pytest.approx(lit / 2, abs=1.5)
        cam.set_exposure(2.0)
        assert cam.capture_gray("static_balance").exposure == 2.0  # ISO 800 at 8000 us
        assert cam.capture_gray("dynamic_fast").exposure == 1.0  # ISO 1600 already: no more


def test_without_the_metadata_check_the_old_exposure_leaks(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(OakCamera, "_exposed_as", lambda self, frame, exposure: True)
    with OakCamera("oak://", backend=FakeOak(control_delay_s=0.1).backend()) as cam:
        nominal = float(cam.capture_gray("static_balance").image[80:].mean())
        cam.set_exposure(0.5)
        first = cam.capture_gray("static_balance")
    assert first.exposure == 1.0  # the frame says so: it still had the old exposure
    assert float(first.image[80:].mean()) == pytest.approx(nominal, abs=1.5)


def test_frames_without_exposure_metadata_are_settled_by_time() -> None:
    """Should the device's frames not say what exposure they had, a change still lands: frames
    exposed within CONTROL_SETTLE_FRAMES of it are discarded, and a warning says why."""
    with OakCamera("oak://", backend=FakeOak(exposure_metadata=False).backend()) as cam:
        nominal = float(cam.capture_gray("static_balance").image[80:].mean())
        cam.set_exposure(0.5)
        darker = cam.capture_gray("static_balance")
    assert darker.exposure == 0.5  # as commanded: nothing else to go by
    assert float(darker.image[80:].mean()) - 39.5 == pytest.approx((nominal - 39.5) / 2, abs=1.5)


def test_a_mode_the_sensor_gain_cannot_brighten_is_refused() -> None:
    short = replace(MODES["dynamic_fast"], name="too_short", gray_exposure_us=1000)
    with pytest.raises(ConfigError, match=r"too_short: a 1000 us exposure needs ISO 3200"):
        stream_settings(short)


def test_depthai_defaults_would_spoil_the_capture() -> None:
    """The fake keeps depthai's habits: what the fixes prevent does happen without them."""
    oak = FakeOak(autocal_s=0.0)
    with OakCamera("oak://", backend=oak.backend()) as cam:
        cam.capture_depth("static_fast")
        stereo = oak.devices[-1].pipeline.stereo  # type: ignore[union-attr]
        assert stereo is not None
        stereo.initialConfig.setConfidenceThreshold(200)  # v2's value, read the v3 way
        with pytest.raises(BadFrame, match="has no valid pixel"):  # depth all but empty
            cam.capture_depth("static_fast")
        stereo.initialConfig.setConfidenceThreshold(55)
        stereo.initialConfig.postProcessing.decimationFilter.decimationFactor = 2  # the preset's
        with pytest.raises(BadFrame, match="depth frame is 640x400, expected 1280x800"):
            cam.capture_depth("static_fast")
    host = dai.Pipeline(False)
    assert host.getAutoCalibrationMode() == dai.Pipeline.AutoCalibrationMode.ON_START
    prepare_pipeline(host)  # on depthai's own pipeline object
    assert host.getAutoCalibrationMode() == dai.Pipeline.AutoCalibrationMode.OFF


def test_depth_lies_on_the_gray_grid() -> None:
    with OakCamera("oak://", backend=FakeOak().backend()) as cam:
        gray, depth = cam.acquire("static_fast")
    dark_rows = np.flatnonzero((gray.image[2:, 16:] < 10).all(axis=1)) + 2
    empty_rows = np.flatnonzero((depth.depth == 0).all(axis=1))
    assert dark_rows.max() == empty_rows.max()  # the matte strip ends on the same row


def test_intrinsics_are_the_rectified_left_frames_own() -> None:
    for first in ("static_fast", "dynamic_fast"):  # 800P, and 400P scaled back to 800P
        with OakCamera("oak://", backend=FakeOak().backend()) as cam:
            cam.acquire(first)
            intr = cam.intrinsics
        assert (intr.fx, intr.fy, intr.cx, intr.cy) == (880.0, 880.0, 639.5, 399.5)  # CAM_C's
        assert intr.source == "rectified-left frame transformation"


def test_the_stated_baseline_is_the_calibrated_one_and_puts_depth_on_its_steps() -> None:
    # One frame of 400P depth with 3 fractional bits: the depth the device sends is f B 2^3 / n,
    # and the driver's intrinsics must say which f B. depthai's getBaselineDistance returns the
    # board design's 75 mm unless told otherwise; this device was calibrated at 75.1 mm, and at
    # 400 mm those two grids are 0.9 of a step apart.
    with OakCamera("oak://", backend=FakeOak().backend()) as cam:
        _, depth = cam.acquire("dynamic_fast")
        intr = cam.intrinsics
    assert intr.baseline_mm == pytest.approx(75.1, abs=1e-3)
    z = depth.depth[depth.depth > 0] * intr.mm_per_unit()
    mode = MODES["dynamic_fast"]

    def on_grid(baseline_mm: float) -> float:
        n = mode.disparity_grid(intr.fx, baseline_mm).scale_mm / z
        return float(np.mean(np.abs(n - np.rint(n)) < 0.1))

    assert on_grid(intr.baseline_mm) > 0.99 and on_grid(75.0) < 0.5
    with OakCamera("oak://", backend=FakeOak(calibrated_baseline=False).backend()) as cam:
        cam.open()
        assert cam.intrinsics.baseline_mm == 0.0  # not known: no steps are stated


def test_unplug_is_a_lost_device_at_once_and_reopen_rebuilds() -> None:
    oak = FakeOak()  # left to depthai, the streams would idle for 10 s
    cam = OakCamera("oak://", backend=oak.backend())
    cam.open()
    cam.acquire("dynamic_fast")
    oak.unplug()
    t0 = time.monotonic()
    with pytest.raises(CameraUnavailable, match="lost"):
        cam.acquire("dynamic_fast")
    assert time.monotonic() - t0 < 2.0 and not cam.online
    with pytest.raises(CameraUnavailable, match="no OAK device found"):
        cam.open()
    oak.plug()
    cam.open()
    gray, _ = cam.acquire("dynamic_fast")
    assert cam.online and oak.connects == 3  # open, rebuild for the mode, reopen in it
    assert gray.seq > 2  # our sequence keeps counting across the rebuild
    cam.close()


def test_with_v3_reconnection_an_unplug_would_look_like_a_slow_camera(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(depthai_backend, "MAX_RECONNECTION_ATTEMPTS", 3)  # depthai's way
    oak = FakeOak(reconnect_idle_s=30.0)
    with OakCamera("oak://", backend=oak.backend()) as cam:
        cam.acquire("dynamic_fast")
        oak.unplug()
        with pytest.raises(CaptureTimeout):
            cam.acquire("dynamic_fast")
        assert cam.online  # the loss went unnoticed: what MAX_RECONNECTION_ATTEMPTS = 0 prevents


def test_each_mode_maps_to_device_settings_and_a_mode_change_rebuilds() -> None:
    assert stream_settings(MODES["dynamic_fast"]).stereo_width == 640
    assert stream_settings(MODES["static_quality"]).extended_disparity
    assert stream_settings(MODES["static_quality"]).preset == "HIGH_DETAIL"
    assert stream_settings(MODES["dynamic_balance"]).median == "KERNEL_5x5"
    oak = FakeOak()
    with OakCamera("oak://", backend=oak.backend()) as cam:
        cam.acquire("static_balance")
        cam.acquire("static_balance")
        assert oak.connects == 1
        cam.acquire("dynamic_fast")
        assert oak.connects == 2


def test_depth_averaging_needs_a_majority_of_valid_samples() -> None:
    frames = [
        np.array([[400, 0, 0]], np.uint16),
        np.array([[402, 0, 300]], np.uint16),
        np.array([[404, 500, 302]], np.uint16),
        np.array([[0, 0, 0]], np.uint16),
    ]
    assert average_depth(frames).tolist() == [[402, 0, 301]]


def test_depth_comes_in_eighths_of_a_millimetre() -> None:
    # The device sends 1/8 mm and the mean of a mode's frames keeps it: in whole millimetres a
    # face-on ring's flat top rounds one way (settings.DEPTH_UNITS_PER_M).
    oak = FakeOak()
    with OakCamera("oak://", backend=oak.backend()) as cam:
        depth = cam.capture_depth("static_quality")
        units = depth.depth[100:][depth.depth[100:] > 0]
        assert cam.intrinsics.depth_scale == DEPTH_UNITS_PER_M == 8000.0
        assert np.mean(units % 8 != 0) > 0.5  # steps finer than a millimetre
        assert abs(float(np.mean(units)) * cam.intrinsics.mm_per_unit() - SCENE_MM) < 0.05
        # With depthai's default unit (whole mm) the same frames would read 8 times too near.
        stereo = oak.devices[-1].pipeline.stereo  # type: ignore[union-attr]
        assert stereo is not None
        stereo.initialConfig.algorithmControl.depthUnit = (
            dai.StereoDepthConfig.AlgorithmControl.DepthUnit.MILLIMETER
        )
        coarse = cam.capture_depth("static_quality").depth[100:]
        assert np.median(coarse[coarse > 0]) * cam.intrinsics.mm_per_unit() == SCENE_MM / 8


def test_a_device_stuck_on_usb_gets_a_usb_reset() -> None:
    bus = FakeUsbBackend([FakeUsbDevice(bus=2, port_numbers=(3,), idProduct=0xF63B, speed=4)])
    cam = OakCamera("oak://", backend=FakeOak(present=False).backend(), usb_backend=bus)
    with pytest.raises(CameraUnavailable, match=r"USB 2\.3 .* USB reset issued"):
        cam.open()
    assert bus.devices[0].resets == [1]
    with pytest.raises(CameraUnavailable, match="USB reset already issued"):
        cam.open()  # the back-off retries soon after: no second reset for a while
    assert bus.devices[0].resets == [1]
    empty = OakCamera(
        "oak://", backend=FakeOak(present=False).backend(), usb_backend=FakeUsbBackend([])
    )
    with pytest.raises(CameraUnavailable, match="no OAK device found"):
        empty.open()
    failing = FakeUsbBackend(
        [FakeUsbDevice(bus=2, port_numbers=(3,), idProduct=0xF63D, speed=4, reset_fails=True)]
    )
    cam = OakCamera("oak://", backend=FakeOak(present=False).backend(), usb_backend=failing)
    with pytest.raises(CameraUnavailable, match=r"USB reset failed: .*Entity not found"):
        cam.open()


def test_device_selection_by_id_or_port_path() -> None:
    for wanted in ("14442C10D13EABCE00", "1.3", "2.3"):  # the bus may change when it boots
        with OakCamera(f"oak://{wanted}", wanted, backend=FakeOak().backend()) as cam:
            assert cam.device is not None and cam.device.name == "1.3"
    with pytest.raises(CameraUnavailable, match=r"device NOPE not found; present: 14442C"):
        OakCamera("oak://NOPE", "NOPE", backend=FakeOak().backend()).open()
    with pytest.raises(ConfigError, match="oak:// takes no parameters"):
        camera_for_url("oak://?fps=60")


def _bus() -> FakeUsbBackend:
    return FakeUsbBackend(
        [
            FakeUsbDevice(bus=2, port_numbers=(3,), idProduct=0xF63B, speed=4),
            FakeUsbDevice(bus=1, port_numbers=(1, 4), idProduct=0xF63B, speed=3),  # USB2
            FakeUsbDevice(bus=1, port_numbers=(2,), idProduct=0x2485, speed=3, denied=True),
            FakeUsbDevice(bus=1, port_numbers=(5,), idProduct=0x1234, speed=3),  # not an OAK
        ]
    )


def test_usb_listing_reports_speed_state_and_permissions() -> None:
    cams = {c.port_path: c for c in list_cameras(backend=_bus())}
    assert set(cams) == {"2.3", "1.1.4", "1.2"}
    assert cams["2.3"].state == "booted" and cams["2.3"].speed == "super"
    assert cams["2.3"].problem is None and not cams["2.3"].usb2
    assert cams["1.1.4"].usb2 and "USB2" in (cams["1.1.4"].problem or "")
    denied = cams["1.2"]
    assert denied.state == "unbooted" and not denied.accessible
    assert "80-ringlocd-oak.rules" in (denied.problem or "")


def test_usb_reset_finds_the_device_by_port_path() -> None:
    bus = _bus()
    assert reset("2.3", backend=bus)
    assert bus.devices[0].resets == [1]
    assert not reset("9.9", backend=bus)
    assert port_path(bus.devices[1]) == "1.1.4"


@pytest.mark.skipif(camera_attached(), reason="an OAK camera is attached to this machine")
def test_devices_cli_prints_an_empty_list_without_cameras(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert cli_main(["devices", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == []
    assert cli_main(["devices"]) == 0
    assert "no OAK devices" in capsys.readouterr().out


@pytest.mark.slow
def test_daemon_without_camera_stays_up_and_recovers_when_one_appears() -> None:
    port = free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tests.fake_oak_daemon",
            "--listen",
            endpoint(port),
            "--appear-after",
            "4",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        states = []
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline:
            try:
                with client(port) as s:
                    h, _ = get_json(s, "ringloc/cam0/health", timeout=1.0)
            except zenoh.ZError:  # not listening yet
                h = None
            if h is not None:
                states.append((h["state"], h["reason"]))
                if h["state"] == "ok" and h["frames"]["processed"] > 0:
                    break
            time.sleep(0.3)
        offline = [r for s, r in states if s == "camera_offline"]
        assert offline and "no OAK device found" in offline[0]
        assert states[-1][0] == "ok"
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=10)
    assert proc.returncode == 0
    assert "Traceback" not in err
