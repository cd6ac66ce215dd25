"""Exposure control: the controller on the rings, and the cameras that carry it out."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from ringlocd.clock import VirtualClock
from ringlocd.drivers import camera_for_url
from ringlocd.drivers.base import EXPOSURE_RANGE
from ringlocd.errors import BadRecording, ConfigError
from ringlocd.exposure import CLIPPED_STEP, HIGH_DN, LOW_DN, TARGET_DN, next_exposure, ring_level
from ringlocd.frames import GrayFrame
from ringlocd.pipeline.types import Detection, FrameResult, RingPose
from ringlocd.recording import Take, TakeWriter

from .conftest import SIM_URL


def _frame(levels: list[float], exposure: float = 1.0) -> tuple[GrayFrame, FrameResult]:
    """A gray image of flat boxes at ``levels`` (DN) on dark skin, each a proposal."""
    image = np.full((200, 400), 40, np.uint8)
    proposals = []
    for k, level in enumerate(levels):
        x = 10 + 60 * k
        image[50:100, x : x + 50] = round(level)
        proposals.append(Detection((x, 50, 50, 50), 0.9, "original"))
    result = FrameResult(markers=(), rejected=(), proposals=tuple(proposals))
    return GrayFrame(image, 1, 0, "static_balance", exposure=exposure), result


def test_a_clipped_ring_halves_the_exposure_and_a_dim_one_raises_it_to_the_target() -> None:
    gray, result = _frame([255, 255, 120])  # the median ring is clipped
    assert next_exposure(gray, result) == pytest.approx(CLIPPED_STEP)
    gray, result = _frame([45, 50, 60], exposure=0.5)
    assert next_exposure(gray, result) == pytest.approx(0.5 * TARGET_DN / 50)
    gray, result = _frame([240, 245, 250], exposure=2.0)
    assert next_exposure(gray, result) == pytest.approx(2.0 * TARGET_DN / 245)


def test_inside_the_band_and_without_a_ring_the_exposure_holds() -> None:
    for levels in ([LOW_DN + 1, 150, HIGH_DN - 1], [100, 200]):
        gray, result = _frame(levels, exposure=0.7)
        assert next_exposure(gray, result) == 0.7
    gray, result = _frame([], exposure=1.3)
    assert ring_level(gray.image, result) is None and next_exposure(gray, result) == 1.3
    gray, result = _frame([0, 0, 0])  # black boxes: no division by zero, the most it can ask
    assert np.isfinite(next_exposure(gray, result))
    for bad in (0.0, float("nan")):  # a source's bad metadata: start again from the mode's own
        gray, result = _frame([150], exposure=bad)
        assert next_exposure(gray, result) == 1.0


def test_a_hold_keeps_what_was_asked_not_what_a_stepped_gain_reported() -> None:
    """A sensor that applies gain in steps reports x0.996 for x1: holding the reported value
    would creep down by that much every frame; a step still starts from what the frame had."""
    gray, result = _frame([150], exposure=0.996)
    assert next_exposure(gray, result, asked=1.0) == 1.0
    gray, result = _frame([50], exposure=0.996)
    assert next_exposure(gray, result, asked=1.0) == pytest.approx(0.996 * TARGET_DN / 50)


def test_the_median_ring_decides_not_a_lone_bright_sticker() -> None:
    gray, result = _frame([255, 170, 175])
    assert ring_level(gray.image, result) == 175.0 and next_exposure(gray, result) == 1.0


def test_published_rings_decide_not_the_stickers_around_them() -> None:
    """Two clipped stickers and one ring at 170 DN: with the ring published, its box alone is
    measured and the exposure holds; with nothing published the proposals' median (clipped)
    halves it."""
    gray, result = _frame([255, 170, 255])
    assert next_exposure(gray, result) == pytest.approx(CLIPPED_STEP)
    ring = result.proposals[1]
    x, y, w, h = ring.box
    pose = RingPose((0.0, 0.0, 400.0), None, None, {}, (x - 10, y - 10, w + 20, h + 20))
    published = replace(result, markers=(pose,))
    assert ring_level(gray.image, published) == 170.0 and next_exposure(gray, published) == 1.0


def test_the_sim_exposes_as_asked_and_says_so_in_each_frame() -> None:
    with camera_for_url(SIM_URL, clock=VirtualClock()) as cam:
        base = cam.capture_gray("static_balance")
        assert base.exposure == 1.0
        assert cam.set_exposure(0.5) == 0.5
        gray, depth = cam.acquire("static_balance")
        assert gray.exposure == 0.5 and depth.after is not None and depth.after.exposure == 0.5
        bright = base.image > 100  # the rings and stickers under the flood
        ratio = gray.image[bright].astype(float).mean() / base.image[bright].mean()
        assert 0.45 < ratio < 0.6  # half the light, plus the unchanged ambient share
        assert cam.set_exposure(100.0) == EXPOSURE_RANGE[1]  # clamped to the contract's range
        assert cam.capture_gray("static_balance").exposure == EXPOSURE_RANGE[1]
        assert cam.capture_gray("dynamic_fast").exposure == 1.0  # ISO 1600: nothing to add


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf"), "2"])
def test_a_bad_exposure_scale_is_a_config_error(bad: object) -> None:
    with camera_for_url(SIM_URL, clock=VirtualClock()) as cam:
        with pytest.raises(ConfigError, match="exposure scale must be a positive number"):
            cam.set_exposure(bad)  # type: ignore[arg-type]
        assert cam.capture_gray("static_balance").exposure == 1.0  # the camera kept its own


def test_the_fault_wrapper_passes_the_exposure_on() -> None:
    with camera_for_url(SIM_URL + "&disconnect_after=1000", clock=VirtualClock()) as cam:
        cam.set_exposure(0.25)
        assert cam.capture_gray("static_balance").exposure == 0.25


def test_a_take_keeps_the_exposure_it_was_recorded_at(tmp_path: Path) -> None:
    with camera_for_url(SIM_URL, clock=VirtualClock()) as cam:
        cam.set_exposure(0.5)
        gray, depth = cam.acquire("static_balance")
        writer = TakeWriter(tmp_path / "take", cam.intrinsics, "cam0")
        writer.write(0, gray, depth)
        writer.close()
    with camera_for_url(f"replay://{tmp_path / 'take'}", clock=VirtualClock()) as replay:
        replay.set_exposure(2.0)  # a take cannot: it delivers what it recorded
        again, again_depth = replay.acquire("static_balance")
    assert again.exposure == 0.5 and again_depth.after is not None
    assert again_depth.after.exposure == 0.5
    assert np.array_equal(again.image, gray.image)
    frames = tmp_path / "take" / "frames.jsonl"
    frames.write_text(frames.read_text().replace('"gray_exposure": 0.5', '"gray_exposure": -1'))
    with pytest.raises(BadRecording, match=r"frames.jsonl:1: 'gray_exposure' must be a positive"):
        Take(tmp_path / "take")
