"""Acceptance tests on the CT-room workstation with a real OAK-D Pro: run with --hardware."""

from __future__ import annotations

import numpy as np
import pytest

from ringlocd.check import check_camera, passed
from ringlocd.drivers import camera_for_url
from ringlocd.drivers.oak.usb import list_cameras
from ringlocd.modes import MODES
from ringlocd.pipeline import locate_frame

pytestmark = pytest.mark.hardware


def test_the_camera_is_on_usb3_with_permissions() -> None:
    cams = list_cameras()
    assert cams, "no OAK device on the USB bus"
    assert all(c.accessible for c in cams), [c.problem for c in cams]
    assert any(c.speed in ("super", "super_plus") for c in cams), [c.speed for c in cams]


def test_two_step_frames_keep_the_contract_and_the_lights_apart() -> None:
    with camera_for_url("oak://") as cam:
        intr = cam.intrinsics
        assert (intr.width, intr.height) == (1280, 800) and 700 < intr.fx < 1100
        gray, depth = cam.acquire("static_balance")
        speckled, _ = cam.capture_oneshot("oneshot")
    assert gray.image.shape == depth.depth.shape == intr.shape
    assert (depth.depth > 0).mean() > 0.3

    def high_freq(img: np.ndarray) -> float:
        return float(np.mean(np.abs(np.diff(img.astype(float), axis=0))))

    # With the projector off, the gray image has no dots: far less pixel-to-pixel variation.
    assert high_freq(speckled.image) > 1.5 * high_freq(gray.image)


def test_an_exposure_change_reaches_the_sensor_and_the_frames_say_so() -> None:
    """The runtime CameraControl lands, the driver waits for frames that show it, and the
    image darkens with it; every mode's gray image is about as bright at exposure 1, and every
    mode's depth still fills (the gain per mode brightens the projector's dots too)."""
    with camera_for_url("oak://") as cam:
        levels = {m: float(np.mean(cam.capture_gray(m).image)) for m in MODES if m != "oneshot"}
        fill = {m: float((cam.acquire(m)[1].depth > 0).mean()) for m in MODES}
        full = cam.capture_gray("static_balance")
        cam.set_exposure(0.5)
        half = cam.capture_gray("static_balance")
    assert full.exposure == 1.0 and half.exposure == pytest.approx(0.5, abs=0.01)
    assert float(np.mean(half.image)) < 0.8 * float(np.mean(full.image))
    assert max(levels.values()) < 1.5 * min(levels.values()), levels
    assert min(fill.values()) > 0.3, fill  # the per-mode gain also brightens the dots


def test_a_ring_in_view_is_located() -> None:
    with camera_for_url("oak://") as cam:
        gray, depth = cam.acquire("static_quality")
        result = locate_frame(gray.image, depth.depth, cam.intrinsics)
    assert result.markers, [r.reason for r in result.rejected]


def test_the_first_day_check_passes_on_the_real_camera() -> None:
    items = check_camera(camera_for_url("oak://"), list(MODES.values()), 4, progress=False)
    assert passed(items), [(i.mode, i.name, i.reason) for i in items if i.status != "pass"]
    sources = {i.value["source"] for i in items if i.name == "intrinsics"}
    assert sources == {"rectified-left frame transformation"}, sources
