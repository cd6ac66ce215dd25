"""Motion during the depth step: the gray image after it, the shift, the correction, the refusal."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from ringlocd.bench.matching import match
from ringlocd.clock import VirtualClock
from ringlocd.drivers import camera_for_url
from ringlocd.frames import DepthFrame, GrayFrame, Intrinsics
from ringlocd.pipeline import locate_pair
from ringlocd.pipeline.motion import roi_shift
from ringlocd.recording import TakeWriter

# A breath caught between the gray and the depth step, seen at 40 deg: the ring moves about 1.3 mm
# sideways in the image between the two gray images.
MOVED = "sim://?seed=8&rings=3&distractors=0&tilt_deg=40&distance_mm=430&motion_mm=2&clock=virtual"


def _pair(url: str) -> tuple[GrayFrame, DepthFrame, Intrinsics]:
    with camera_for_url(url, clock=VirtualClock()) as cam:
        gray, depth = cam.acquire("static_balance")
        return gray, depth, cam.intrinsics


def _errors(gray: GrayFrame, depth: DepthFrame, intr: Intrinsics) -> list[tuple[float, float]]:
    """(error, r95) of every published pose against the depth step's truth."""
    result = locate_pair(gray, depth, intr)
    assert depth.truth is not None
    truth = depth.truth.markers
    m = match(result.markers, truth)
    return [
        (
            float(
                np.linalg.norm(
                    np.subtract(result.markers[i].entry_point_mm, truth[j].entry_point_mm)
                )
            ),
            float(result.markers[i].r95_mm or 0.0),
        )
        for j, i in enumerate(m.of_truth)
        if i is not None
    ]


def test_a_two_step_acquisition_brackets_the_depth_step_with_a_second_gray_image() -> None:
    gray, depth, _ = _pair(MOVED)
    assert depth.after is not None
    assert gray.seq < depth.seq < depth.after.seq
    assert gray.stamp_ns < depth.stamp_ns < depth.after.stamp_ns
    assert depth.after.image.shape == gray.image.shape and depth.after.mode == gray.mode
    with camera_for_url(MOVED, clock=VirtualClock()) as cam:
        _, oneshot = cam.acquire("oneshot")
    assert oneshot.after is None  # one exposure: nothing to bracket


def test_the_shift_between_the_gray_images_is_measured_to_a_few_hundredths_of_a_pixel() -> None:
    gray, _, _ = _pair("sim://?seed=9&rings=1&distractors=0&tilt_deg=20&psf_px=2&clock=virtual")
    roi = (560, 320, 160, 160)
    for du, dv in ((0.0, 0.0), (0.37, -0.21), (-1.8, 2.6), (4.2, 0.5)):
        m = np.float32([[1, 0, du], [0, 1, dv]])
        moved = cv2.warpAffine(gray.image, m, gray.image.shape[::-1], flags=cv2.INTER_CUBIC)
        got = roi_shift(gray.image, moved, roi)
        assert abs(got[0] - du) < 0.06 and abs(got[1] - dv) < 0.06, (du, dv, got)


def test_a_ring_that_moved_during_the_depth_step_is_never_published_wrong() -> None:
    gray, depth, intr = _pair(MOVED)
    blind = _errors(gray, replace(depth, after=None), intr)  # as before: no second gray image
    assert blind and max(e for e, _ in blind) > 1.0  # poses 1-2 mm off, with a small r95
    assert any(e > r for e, r in blind)
    result = locate_pair(gray, depth, intr)
    for e, r in _errors(gray, depth, intr):
        assert e <= r and e < 0.5  # corrected half-way, and the rest stated
    moved = [r.reason for r in result.rejected if "during the depth step" in r.reason]
    assert len(moved) + len(result.markers) >= 3  # every ring is a pose or a named refusal


def test_a_still_ring_keeps_its_pose_bit_for_bit_within_the_shift_noise() -> None:
    url = MOVED.replace("motion_mm=2", "motion_mm=0")
    gray, depth, intr = _pair(url)
    with_after = locate_pair(gray, depth, intr)
    assert with_after.markers
    for pose in with_after.markers:
        assert pose.quality["motion_px"] < 0.05
    a, b = _errors(gray, depth, intr), _errors(gray, replace(depth, after=None), intr)
    assert len(a) == len(b) and all(abs(x[0] - y[0]) < 0.01 for x, y in zip(a, b, strict=True))


def test_a_take_keeps_the_after_image(tmp_path: Path) -> None:
    gray, depth, intr = _pair(MOVED)
    with TakeWriter(tmp_path / "take", intr, "cam0") as w:
        w.write(0, gray, depth)
    assert (tmp_path / "take" / "000000.after.png").exists()
    with camera_for_url(f"replay://{tmp_path / 'take'}", clock=VirtualClock()) as cam:
        g2, d2 = cam.acquire("static_balance")
    assert d2.after is not None and depth.after is not None
    assert np.array_equal(d2.after.image, depth.after.image)
    assert d2.after.stamp_ns == depth.after.stamp_ns
    replayed, live = locate_pair(g2, d2, intr), locate_pair(gray, depth, intr)
    assert replayed.markers == live.markers and replayed.rejected == live.rejected
