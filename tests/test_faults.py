"""Fault injection is a camera that wraps any other (drivers/faults.py), oak:// included."""

from __future__ import annotations

import pytest

from ringlocd.clock import VirtualClock
from ringlocd.drivers import camera_for_url
from ringlocd.drivers.faults import FaultParams, FaultyCamera
from ringlocd.drivers.oak.camera import OakCamera
from ringlocd.errors import BadFrame, CameraUnavailable, ConfigError

from .fakes.fake_depthai import FakeOak


def test_fault_parameters_wrap_any_source_and_the_source_never_sees_them() -> None:
    cam = camera_for_url("oak://?corrupt_every=3&disconnect_after=100")
    assert isinstance(cam, FaultyCamera) and isinstance(cam.inner, OakCamera)
    assert cam.plan == FaultParams(corrupt_every=3, disconnect_after=100)
    assert cam.inner.url == cam.url and not cam.online  # built, not opened: no hardware touched
    assert not isinstance(camera_for_url("sim://?rings=1"), FaultyCamera)
    with pytest.raises(ConfigError, match="corrupt_every=x"):
        camera_for_url("sim://?corrupt_every=x")
    with pytest.raises(ConfigError, match="oak:// takes no parameters"):
        camera_for_url("oak://?corrupt_every=2&rings=3")


def test_a_soak_on_the_oak_driver_gets_corrupt_frames_and_a_disconnect() -> None:
    oak = FakeOak()
    clock = VirtualClock()
    cam = FaultyCamera(
        OakCamera("oak://", backend=oak.backend()),
        FaultParams(corrupt_every=2, disconnect_after=5, disconnect_for_s=1.0),
        clock,
    )
    outcomes = []
    with cam:
        for _ in range(4):
            try:
                gray, depth = cam.acquire("static_fast")
                outcomes.append(("ok", gray.image.shape, depth.depth.shape))
            except BadFrame as exc:
                outcomes.append(("bad", str(exc)))
            except CameraUnavailable as exc:
                outcomes.append(("lost", str(exc)))
                break
        assert outcomes[0][0] == "ok" and outcomes[0][1] == (800, 1280)
        assert outcomes[1][0] == "bad" and "no valid pixel" in outcomes[1][1]  # zero depth
        assert outcomes[-1][0] == "lost" and "USB disconnect (simulated)" in outcomes[-1][1]
        assert not cam.online and not cam.inner.online  # the device was released
        with pytest.raises(CameraUnavailable, match="back in"):
            cam.open()  # inside the disconnect window
        clock.sleep(1.1)
        cam.open()
        assert cam.online and cam.inner.online
        gray, depth = cam.acquire("static_fast")  # the real driver delivers again
        assert depth.depth.any()


def test_a_wrapped_camera_that_loses_its_device_reopens_it() -> None:
    oak = FakeOak()
    cam = FaultyCamera(OakCamera("oak://", backend=oak.backend()), FaultParams(), VirtualClock())
    with cam:
        cam.acquire("static_fast")
        cam.inner.close()  # the device went away under the wrapper
        assert not cam.online
        cam.open()
        assert cam.online and cam.acquire("static_fast")[1].depth.any()
