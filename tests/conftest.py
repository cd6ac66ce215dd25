"""Shared fixtures. Hardware tests run only with --hardware and a camera attached."""

from __future__ import annotations

from pathlib import Path

import pytest

from ringlocd.cli import main as cli_main

# A small scene that renders quickly: two rings, one distractor, a little tilt, virtual time.
SIM_URL = "sim://?seed=3&rings=2&distractors=1&tilt_deg=20&clock=virtual"


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--hardware", action="store_true", help="run tests that need a real OAK-D Pro")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--hardware"):
        return
    skip = pytest.mark.skip(reason="needs a real camera: run with --hardware")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def sim_take(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 3-frame take of SIM_URL, recorded through the CLI."""
    out = tmp_path_factory.mktemp("takes") / "sim3"
    rc = cli_main(["record", "--source", SIM_URL, "--frames", "3", "--out", str(out), "--json"])
    assert rc == 0
    return out


def camera_attached() -> bool:
    """True when an OAK device is on this machine's USB bus (tests that assume none skip)."""
    from ringlocd.drivers.oak.usb import list_cameras

    try:
        return bool(list_cameras())
    except (ValueError, OSError):  # no libusb backend, or the bus cannot be read: none seen
        return False
