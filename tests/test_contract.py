"""One contract suite for every camera backend (sim and replay here; the OAK fake joins later)."""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from ringlocd.clock import VirtualClock
from ringlocd.drivers import Camera, camera_for_url
from ringlocd.drivers.oak.camera import OakCamera
from ringlocd.errors import CameraUnavailable, ConfigError
from ringlocd.modes import DEFAULT_MODE, MODES

from .conftest import SIM_URL
from .fakes.fake_depthai import FakeOak

RECORDED_MODE = DEFAULT_MODE  # conftest's sim_take is recorded in record's default mode


@pytest.fixture(params=["sim", "replay", "oak-fake", "faulty-sim"])
def camera(request: pytest.FixtureRequest, sim_take: Path) -> Iterator[Camera]:
    cam: Camera
    if request.param == "sim":
        cam = camera_for_url(SIM_URL, clock=VirtualClock())
    elif request.param == "replay":
        cam = camera_for_url(f"replay://{sim_take}?loop=1", clock=VirtualClock())
    elif request.param == "faulty-sim":  # the fault wrapper, with no fault due: a camera too
        cam = camera_for_url(SIM_URL + "&disconnect_after=1000", clock=VirtualClock())
    else:  # the real OAK driver, with a fake at the depthai boundary
        cam = OakCamera("oak://", backend=FakeOak().backend())
    yield cam
    cam.close()


def test_construction_touches_nothing_and_intrinsics_need_open(camera: Camera) -> None:
    assert not camera.online
    with pytest.raises(CameraUnavailable):
        _ = camera.intrinsics
    with pytest.raises(CameraUnavailable):
        camera.capture_gray("static_fast")


def test_open_and_close_are_idempotent(camera: Camera) -> None:
    camera.open()
    camera.open()
    assert camera.online
    camera.close()
    camera.close()
    assert not camera.online
    with camera as cam:
        assert cam.online
    assert not camera.online


def test_intrinsics_describe_the_frames(camera: Camera) -> None:
    with camera:
        intr = camera.intrinsics
        assert intr.fx > 0 and intr.fy > 0 and intr.depth_scale > 0
        assert 0 < intr.cx < intr.width and 0 < intr.cy < intr.height
        gray = camera.capture_gray("static_fast")
        depth = camera.capture_depth("static_fast")
    assert gray.image.dtype == np.uint8 and gray.image.shape == intr.shape
    assert depth.depth.dtype == np.uint16 and depth.depth.shape == intr.shape
    valid = depth.depth > 0
    assert 0.3 < valid.mean() < 1.0  # a real scene: mostly valid, some holes
    # depth_scale says the unit: the scene (about 400 mm away) must come out in millimetres.
    assert 200 < np.median(depth.depth[valid]) * intr.mm_per_unit() < 1000
    assert gray.image.std() > 5  # not blank


def test_stamps_and_sequence_never_go_backwards(camera: Camera) -> None:
    with camera:
        frames = []
        for _ in range(2):
            g, d = camera.acquire("static_fast")
            frames += [g, d]
        g, d = camera.capture_oneshot("oneshot")
        frames += [g, d]
    seqs = [f.seq for f in frames]
    stamps = [f.stamp_ns for f in frames]
    assert seqs == sorted(seqs) and len(set(seqs)) >= 3
    assert all(b >= a for a, b in itertools.pairwise(stamps))
    assert all(s > 1_600_000_000 * 10**9 for s in stamps)  # CLOCK_REALTIME ns, not monotonic
    assert frames[0].stamp_ns < frames[1].stamp_ns  # gray is taken before its depth


def test_unknown_mode_is_a_config_error(camera: Camera) -> None:
    with camera, pytest.raises(ConfigError, match="unknown quality mode 'turbo'"):
        camera.capture_gray("turbo")


def test_every_mode_delivers(camera: Camera) -> None:
    with camera:
        for name in MODES:
            gray, depth = camera.acquire(name)
            assert gray.image.shape == depth.depth.shape
            assert gray.mode == depth.mode  # one pair, one mode
            # A live source delivers the mode asked for; a take delivers what it recorded.
            assert gray.mode == (RECORDED_MODE if camera.scheme == "replay" else name)
            two_step = not MODES[gray.mode].oneshot
            if two_step and camera.scheme != "replay":  # the after-image brackets depth
                assert depth.after is not None and depth.after.mode == gray.mode


def test_the_sim_opens_as_a_url_parameter_says() -> None:
    cam = camera_for_url("sim://?rings=0&clock=virtual")
    with cam:
        g = cam.capture_gray("static_fast")
    assert g.truth is not None and g.truth.markers == ()
