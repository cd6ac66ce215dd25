"""The latest-wins slot, and a stop in the middle of a long capture."""

from __future__ import annotations

import threading
import time

import pytest

from ringlocd.service.daemon import LatestSlot

from .daemon_util import DaemonProcess, client, get_json
from .test_daemon import UNIT_STOP_TIMEOUT_S


def test_a_new_item_replaces_an_untaken_one_and_says_so() -> None:
    slot = LatestSlot()
    assert slot.put("a") is False  # nothing was waiting
    assert slot.put("b") is True  # "a" was never taken: a dropped frame
    assert slot.take(timeout=0.1) == "b"  # latest wins
    assert slot.take(timeout=0.05) is None
    done = threading.Event()

    def consumer() -> None:
        assert slot.take(timeout=2.0) == "c"
        done.set()

    t = threading.Thread(target=consumer)
    t.start()
    time.sleep(0.05)
    assert slot.put("c") is False  # the consumer was waiting for it
    t.join(timeout=2.0)
    assert done.is_set()


@pytest.mark.slow
def test_a_paced_source_drops_nothing() -> None:
    d = DaemonProcess("sim://?seed=41&rings=1&clock=virtual")  # not real time: paced by processing
    try:
        d.wait_ready()
        with client(d.port) as s:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                h, _ = get_json(s, "ringloc/cam0/health")
                if h is not None and h["frames"]["processed"] >= 4:
                    break
                time.sleep(0.2)
        assert h is not None and h["frames"]["processed"] >= 4
        assert h["frames"]["dropped"] == 0
    finally:
        d.terminate()


@pytest.mark.slow
def test_sigterm_in_the_middle_of_a_long_capture_stops_in_time() -> None:
    # Real time: a static_quality acquisition waits 2.1 s (plus the second gray step).
    d = DaemonProcess("sim://?seed=42&rings=1", extra=("--mode", "static_quality"))
    try:
        d.wait_ready(processed=False)
        time.sleep(1.0)  # inside a capture's wait
        code, took, err = d.terminate()
        assert code == 0, err[-2000:]
        assert took < UNIT_STOP_TIMEOUT_S, took  # systemd's deadline; typically about a second
        assert "stopped" in err
    finally:
        if d.proc.poll() is None:
            d.proc.kill()
