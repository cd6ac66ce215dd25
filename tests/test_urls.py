"""Source URLs: one factory, and clear errors that name the parameter."""

from __future__ import annotations

import pytest

from ringlocd.drivers import camera_for_url
from ringlocd.drivers.sim.camera import SimCamera
from ringlocd.errors import CameraUnavailable, ConfigError


def test_sim_parameters_are_typed() -> None:
    cam = camera_for_url(
        "sim://?seed=9&rings=4&distance_mm=550&tilt_deg=30.5&lux=130"
        "&surround=0&distractors=2&breathing_mm=3"
    )
    assert isinstance(cam, SimCamera)
    p = cam.params
    assert (p.seed, p.rings, p.distance_mm, p.tilt_deg, p.lux) == (9, 4, 550.0, 30.5, 130.0)
    assert (p.surround, p.distractors, p.breathing_mm) == (False, 2, 3.0)


@pytest.mark.parametrize(
    ("url", "message"),
    [
        ("sim://?ringz=2", "unknown parameter 'ringz'"),
        ("sim://?rings=two", "rings='two' is not a valid int"),
        ("sim://?distance_mm=nan", "distance_mm='nan' is not a valid float"),
        ("sim://?tilt_deg=95", "tilt_deg=95 is outside"),
        ("sim://?surround=maybe", "surround='maybe' is not a valid bool"),
        ("sim://?seed=1&seed=2", "'seed' given twice"),
        ("sim://?clock=fast", "clock='fast' must be one of real, virtual"),
        ("replay:///tmp/x?pace=slow", "pace='slow' must be one of recorded, fast"),
        ("replay://relative/take", "absolute path"),
        ("usb://cam", "unknown scheme 'usb'"),
        ("just-a-name", "expected a URL"),
    ],
)
def test_bad_urls_name_the_problem(url: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace("?", r"\?")):
        camera_for_url(url)


def test_oak_builds_without_a_device_and_open_says_none_is_there() -> None:
    cam = camera_for_url("oak://14442C10D13EABCE00")  # construction never touches hardware
    assert not cam.online
    with pytest.raises(CameraUnavailable, match="no OAK device found"):
        cam.open()  # the real depthai backend, on a machine with no camera
