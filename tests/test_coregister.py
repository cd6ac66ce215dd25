"""The depth map's registration to the gray grid, measured on each ring (pipeline/coregister.py).

A lateral registration error moves a tilted plane along the line of sight, and no plane residual
shows it. The rings' 3 mm walls do: these tests shift a rendered depth map by a known amount and
check that the pose stays right, and honest, where the stated registration alone would refuse it.
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from ringlocd.clock import VirtualClock
from ringlocd.drivers import camera_for_url
from ringlocd.frames import DepthFrame, GrayFrame, Intrinsics
from ringlocd.pipeline import locate_pair, refine
from ringlocd.pipeline.coregister import estimate_shift

# Far and steep: where 1 px of misregistration is about 0.5 mm at the entry point.
URL = "sim://?seed=11&rings=3&distractors=0&distance_mm=560&tilt_deg=40&clock=virtual"


def _shifted(depth: DepthFrame, dx: float, dy: float) -> DepthFrame:
    """The depth map resampled (dx, dy) px off the gray grid, as a misregistered device gives
    it: depth sampled at gray pixel p belongs to p + (dx, dy)."""
    h, w = depth.depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    z = depth.depth.astype(np.float32)
    valid = (z > 0).astype(np.float32)
    mx, my = u + np.float32(dx), v + np.float32(dy)
    zs = cv2.remap(z, mx, my, cv2.INTER_LINEAR, borderValue=0.0)
    vs = cv2.remap(valid, mx, my, cv2.INTER_LINEAR, borderValue=0.0)
    out = np.where(vs > 0.999, np.rint(zs), 0).astype(np.uint16)
    return replace(depth, depth=out)


@pytest.fixture(scope="module")
def frame() -> tuple[GrayFrame, DepthFrame, Intrinsics]:
    with camera_for_url(URL, clock=VirtualClock()) as cam:
        gray, depth = cam.acquire("static_balance")
        return gray, depth, cam.intrinsics


def _errors(result, truth) -> list[float]:  # type: ignore[no-untyped-def]
    return [
        min(float(np.linalg.norm(np.subtract(m.entry_point_mm, t.entry_point_mm))) for t in truth)
        for m in result.markers
    ]


def test_a_depth_map_a_pixel_off_keeps_every_ring_where_it_was_without_the_shift(
    frame: tuple[GrayFrame, DepthFrame, Intrinsics], monkeypatch: pytest.MonkeyPatch
) -> None:
    gray, depth, intr = frame
    truth = depth.truth.markers if depth.truth else ()
    stated = replace(intr, registration_px=1.0 / np.sqrt(2.0))  # the device states the truth
    estimates = []

    def spy(*args: object) -> object:
        shift = estimate_shift(*args)  # type: ignore[arg-type]
        estimates.append(shift.d)
        return shift

    monkeypatch.setattr(refine, "estimate_shift", spy)
    measured = locate_pair(gray, _shifted(depth, 0.8, -0.6), stated)  # 1 px off
    assert len(measured.markers) == len(truth) == 3, [r.reason for r in measured.rejected]
    # Each ring measures the shift, to 0.2-0.4 px: on this scene (40 deg, 560 mm) the centre a
    # ring's first estimate starts from (on the plane through the blob's pixels) is off along the
    # tilt, and the walls' predicted heights follow it (README, "Still short"). Over seeds 1-6 and
    # 11 the worst ring was 0.27-0.46 px off with depth rounded to whole millimetres, and 0.32-0.38
    # px in the device's 1/8 mm (the three rings' mean 0.24-0.30 px) ...
    assert len(estimates) == 3
    off = sorted(float(np.linalg.norm(d - [0.8, -0.6])) for d in estimates)
    assert off[2] < 0.5 and float(np.mean(off)) < 0.35, estimates
    # ... and lands where the same frame without the shift puts it.
    exact = locate_pair(gray, depth, stated)
    assert max(_errors(measured, truth)) < max(_errors(exact, truth)) + 0.1
    # Unmeasured, the same shift moves the rings by up to about half a millimetre at this tilt.
    monkeypatch.undo()
    blind = locate_pair(gray, _shifted(depth, 0.8, -0.6), replace(intr, registration_px=0.0))
    assert max(_errors(blind, truth)) > max(_errors(measured, truth)) + 0.1


def test_an_exactly_registered_map_is_left_alone_bit_for_bit_when_nothing_is_stated(
    frame: tuple[GrayFrame, DepthFrame, Intrinsics],
) -> None:
    gray, depth, intr = frame
    a = locate_pair(gray, depth, replace(intr, registration_px=0.0))
    b = locate_pair(gray, depth, replace(intr, registration_px=0.0))
    assert a.as_dict()["markers"] == b.as_dict()["markers"] and len(a.markers) == 3
    # A device that states the default 0.3 px loses no ring to it.
    c = locate_pair(gray, depth, replace(intr, registration_px=0.3))
    assert len(c.markers) == 3, [r.reason for r in c.rejected]


def test_too_few_pixels_give_back_the_prior() -> None:
    intr = Intrinsics(1280, 800, 880.0, 880.0, 640.0, 400.0, registration_px=0.4)
    u = np.arange(10, dtype=float)
    shift = estimate_shift(
        u, u, np.zeros(10), np.array([0.0, 0.0, 400.0]), np.array([0.0, 0.0, -1.0]), intr, 0.4
    )
    assert shift.pixels == 0 and not shift.d.any()
    np.testing.assert_allclose(shift.cov, np.eye(2) * 0.16)
