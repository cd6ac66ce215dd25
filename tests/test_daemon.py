"""The daemon as a subprocess, over real Zenoh sessions on 127.0.0.1 (multicast scouting off)."""

from __future__ import annotations

import json
import queue
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import zenoh

from ringlocd.drivers.sim.params import SimParams
from ringlocd.drivers.sim.scene import build_scene
from ringlocd.errors import ConfigError
from ringlocd.modes import MODES
from ringlocd.service.config import load_config

from .daemon_util import DaemonProcess, client, endpoint, free_port, get_json
from .test_schemas import validate

pytestmark = pytest.mark.slow

# Virtual time: the sim delivers as fast as the daemon processes, so tests do not wait 1.7 s/frame.
SIM = "sim://?seed=31&rings=2&distractors=1&tilt_deg=15&clock=virtual"


def _unit_stop_timeout_s() -> float:
    """TimeoutStopSec of the shipped unit: the stop deadline the product has to meet."""
    unit = (Path(__file__).parents[1] / "systemd" / "ringlocd.service").read_text()
    for line in unit.splitlines():
        if line.startswith("TimeoutStopSec="):
            return float(line.split("=", 1)[1])
    raise AssertionError("the unit sets no TimeoutStopSec")


UNIT_STOP_TIMEOUT_S = _unit_stop_timeout_s()


@pytest.fixture(scope="module")
def daemon() -> Iterator[DaemonProcess]:
    d = DaemonProcess(SIM, camera_id="cam0", extra=("--preview",))
    try:
        d.wait_ready()
        yield d
    finally:
        if d.proc.poll() is None:
            d.terminate()


def _poses(port: int, selector: str, n: int, timeout: float = 30.0) -> list[dict[str, object]]:
    inbox: queue.Queue[bytes] = queue.Queue()
    with client(port) as s:
        sub = s.declare_subscriber(selector, lambda sample: inbox.put(sample.payload.to_bytes()))
        try:
            msgs = [json.loads(inbox.get(timeout=timeout)) for _ in range(n)]
        finally:
            sub.undeclare()
    for msg in msgs:
        validate("poses", msg)  # every message a test receives keeps the published schema
    return msgs


def test_poses_match_the_truth_with_stable_ids(daemon: DaemonProcess) -> None:
    msgs = _poses(daemon.port, "ringloc/cam0/poses", 4)
    truth = build_scene(SimParams(seed=31, rings=2, distractors=1, tilt_deg=15)).truth()
    ids_per_ring: dict[int, set[int]] = {}
    for msg in msgs:
        assert msg["schema"] == "ringloc.poses/1" and msg["camera_id"] == "cam0"
        assert set(msg["stamps_ns"]) == {"gray", "depth", "ready", "published"}
        assert msg["frame_id"] == "cam0_optical"
        # The learned detector does not even propose the sticker; whatever is rejected says why.
        assert len(msg["markers"]) == 2
        assert all(r["reason"] for r in msg["rejected"])
        for m in msg["markers"]:
            dists = [
                np.linalg.norm(np.subtract(m["entry_point_mm"], t.entry_point_mm))
                for t in truth.markers
            ]
            j = int(np.argmin(dists))
            assert dists[j] < 0.5
            ids_per_ring.setdefault(j, set()).add(m["id"])
        assert msg["latency_ms"]["end_to_end"] > 0
    assert all(len(ids) == 1 for ids in ids_per_ring.values())  # one id per ring, every frame
    assert len({next(iter(i)) for i in ids_per_ring.values()}) == 2


# A scene three times too bright for the mode's exposure: every ring clipped at the first frame.
CLIPPED_SIM = "sim://?seed=31&rings=2&tilt_deg=15&exposure=3&clock=virtual"


@pytest.mark.parametrize("auto", [True, False])
def test_the_exposure_follows_the_rings_until_they_stop_clipping(
    auto: bool, tmp_path: Path
) -> None:
    """With auto exposure the daemon darkens a clipped scene within a few frames and then
    publishes every ring; without it the same scene stays refused, each ring with the reason."""
    config = tmp_path / "ringlocd.toml"
    config.write_text(f"[camera]\nauto_exposure = {'true' if auto else 'false'}\n")
    d = DaemonProcess(CLIPPED_SIM, extra=("--config", str(config)))
    try:
        d.wait_ready()
        msgs = _poses(d.port, "ringloc/cam0/poses", 6)
        with client(d.port) as s:
            health, _ = get_json(s, "ringloc/cam0/health")
    finally:
        d.terminate()
    validate("health", health)
    truth = build_scene(SimParams(seed=31, rings=2, tilt_deg=15)).truth()
    last = msgs[-1]
    if not auto:
        assert health["exposure"] == {"auto": False, "last": 1.0, "next": 1.0}
        assert all(not m["markers"] for m in msgs)
        assert sum("clipped" in r["reason"] for r in last["rejected"]) == 2  # one per ring
        return
    assert health["exposure"]["auto"] and 0.2 < health["exposure"]["last"] < 0.5
    assert len(last["markers"]) == 2
    for m in last["markers"]:
        err = min(
            np.linalg.norm(np.subtract(m["entry_point_mm"], t.entry_point_mm))
            for t in truth.markers
        )
        assert err < 0.5


def test_health_latency_and_mode_answer(daemon: DaemonProcess) -> None:
    with client(daemon.port) as s:
        health, _ = get_json(s, "ringloc/cam0/health")
        latency, _ = get_json(s, "ringloc/cam0/latency")
        mode, _ = get_json(s, "ringloc/cam0/mode")
    assert health is not None and health["state"] == "ok"
    assert health["camera"]["online"] and health["camera"]["intrinsics"]["width"] == 1280
    assert health["frames"]["processed"] > 0 and health["last_error"] is None
    assert health["detector"]["name"] == "onnx"  # the default, with the model it loaded
    assert health["detector"]["model"].endswith("ring_detector.onnx")
    assert latency is not None and latency["recent"]["end_to_end"]["p99"] > 0
    assert {"enhance", "detect", "fit", "register", "total"} <= set(latency["recent"])
    since = latency["since_start"]["end_to_end"]
    assert since["n"] >= latency["recent"]["end_to_end"]["n"] and since["max"] >= since["p99"] > 0
    assert mode is not None and mode["mode"] == "static_balance"


def test_preview_is_a_jpeg_of_the_gray_image(daemon: DaemonProcess) -> None:
    inbox: queue.Queue[bytes] = queue.Queue()
    with client(daemon.port) as s:
        sub = s.declare_subscriber(
            "ringloc/cam0/preview", lambda sample: inbox.put(sample.payload.to_bytes())
        )
        try:
            jpeg = inbox.get(timeout=20)
        finally:
            sub.undeclare()
    image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None and image.shape == (800, 1280, 3)
    green = (image[..., 1] > 150) & (image[..., 0] < 80) & (image[..., 2] < 80)
    assert green.sum() > 100  # the located rings are boxed in green


def _first_pose(
    inbox: queue.Queue[bytes], pred: Callable[[dict[str, Any]], bool], timeout: float = 60.0
) -> dict[str, Any]:
    """The first message from ``inbox`` that satisfies ``pred`` (generous deadline)."""
    deadline = time.monotonic() + timeout
    seen = 0
    while (left := deadline - time.monotonic()) > 0:
        try:
            msg = json.loads(inbox.get(timeout=left))
        except queue.Empty:
            break
        seen += 1
        if pred(msg):
            return msg  # type: ignore[no-any-return]
    raise AssertionError(f"none of {seen} pose messages in {timeout:.0f} s was the one awaited")


def _captured_in(mode: str) -> Callable[[dict[str, Any]], bool]:
    """Judged by the frame itself: its label, and the depth step's length on its own stamps
    (virtual time: exactly the mode table's depth_s)."""

    def pred(msg: dict[str, Any]) -> bool:
        gap_s = (msg["stamps_ns"]["depth"] - msg["stamps_ns"]["gray"]) / 1e9
        return bool(msg["mode"] == mode and abs(gap_s - MODES[mode].depth_s) < 1e-3)

    return pred


def test_mode_switch_and_bad_mode(daemon: DaemonProcess) -> None:
    inbox: queue.Queue[bytes] = queue.Queue()
    with client(daemon.port) as s:
        sub = s.declare_subscriber("ringloc/cam0/poses", lambda x: inbox.put(x.payload.to_bytes()))
        ok, _ = get_json(s, "ringloc/cam0/mode?set=static_fast")
        assert ok is not None and ok["mode"] == "static_fast"
        # The switch took effect: frames captured in the new mode are processed and published.
        fast = _first_pose(inbox, _captured_in("static_fast"))
        assert len(fast["markers"]) == 2
        _, err = get_json(s, "ringloc/cam0/mode?set=warp_speed")
        assert err is not None and "unknown quality mode 'warp_speed'" in err
        _, err2 = get_json(s, "ringloc/cam0/mode?colour=blue")
        assert err2 is not None and "unknown parameter 'colour'" in err2
        _, err3 = get_json(s, "ringloc/cam0/health?verbose=1")
        assert err3 is not None and "takes no parameters" in err3
        after, _ = get_json(s, "ringloc/cam0/mode")
        assert after is not None and after["mode"] == "static_fast"  # the bad ones changed nothing
        get_json(s, "ringloc/cam0/mode?set=static_balance")
        back = _first_pose(inbox, _captured_in("static_balance"))
        assert len(back["markers"]) == 2
        sub.undeclare()


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "ringlocd", *args], capture_output=True, text=True, timeout=60
    )


def test_ops_cli_against_a_daemon_and_without_one(daemon: DaemonProcess) -> None:
    ep = endpoint(daemon.port)
    status = _cli("status", "--connect", ep)
    assert status.returncode == 0, status.stderr
    assert "ringlocd cam0: ok" in status.stdout and "processed" in status.stdout
    js = json.loads(_cli("status", "--connect", ep, "--json").stdout)
    assert js["state"] == "ok"
    lat = _cli("latency", "--connect", ep)
    assert lat.returncode == 0 and "end_to_end" in lat.stdout
    watch = _cli("watch", "--connect", ep, "--count", "2")
    assert watch.returncode == 0 and watch.stdout.count("ring(s)") == 2
    mode = _cli("mode", "--connect", ep, "--json")
    assert json.loads(mode.stdout)["camera_id"] == "cam0"
    nobody = endpoint(free_port())
    for cmd in (("status",), ("latency",), ("mode",), ("watch", "--timeout", "2")):
        r = _cli(*cmd, "--connect", nobody, "--timeout", "2")
        assert r.returncode != 0
        assert "ringlocd" in r.stderr and (
            "no daemon answered" in r.stderr or "cannot reach" in r.stderr or "no poses" in r.stderr
        ), r.stderr


def test_two_daemons_share_one_network_and_stop_cleanly() -> None:
    a = DaemonProcess(SIM, camera_id="roomA")
    b = None
    try:
        a.wait_ready()
        b = DaemonProcess(SIM.replace("seed=31", "seed=32"), camera_id="roomB", connect=a.port)
        b.wait_ready()
        inbox: queue.Queue[str] = queue.Queue()
        # The UI's view: one subscription to every camera's poses.
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint(a.port), endpoint(b.port)]))
        conf.insert_json5("listen/endpoints", "[]")
        conf.insert_json5("scouting/multicast/enabled", "false")
        with zenoh.open(conf) as s:
            sub = s.declare_subscriber(
                "ringloc/*/poses",
                lambda x: inbox.put(json.loads(x.payload.to_bytes())["camera_id"]),
            )
            seen = {inbox.get(timeout=30) for _ in range(12)}
            sub.undeclare()
        assert seen == {"roomA", "roomB"}
        for d in (b, a):
            code, took, err = d.terminate()
            assert code == 0, err
            # systemd kills the daemon after TimeoutStopSec; the typical stop time (about a
            # second, bounded by JOIN_S and one sim render) is a load-dependent figure, not a claim.
            assert took < UNIT_STOP_TIMEOUT_S, err
            assert "stopped" in err
    finally:
        for d in (a, b):
            if d is not None and d.proc.poll() is None:
                d.proc.kill()


def test_bad_config_is_named(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[camera]\nsourse = "sim://"\n')
    with pytest.raises(ConfigError, match=r"\[camera\] unknown key 'sourse'"):
        load_config(bad)
    bad.write_text('[camera]\nmode = "turbo"\n')
    with pytest.raises(ConfigError, match="mode: unknown quality mode 'turbo'"):
        load_config(bad)
    bad.write_text("[zenoh]\nlisten = [7447]\n")
    with pytest.raises(ConfigError, match=r"\[zenoh\] listen: expected a list of strings"):
        load_config(bad)
    bad.write_text("[pipeline]\nprocesses = -1\n")
    with pytest.raises(ConfigError, match=r"\[pipeline\] processes: -1 must be 0..16"):
        load_config(bad)
    bad.write_text("[camera\n")
    with pytest.raises(ConfigError, match="bad TOML"):
        load_config(bad)
    cfg = load_config(
        Path(__file__).parents[1] / "systemd" / "ringlocd.example.toml", camera_id="cam7"
    )
    assert cfg.camera_id == "cam7" and cfg.zenoh.listen == ("tcp/127.0.0.1:7447",)
    r = _cli("run", "--config", str(bad))
    assert r.returncode == 2 and "bad TOML" in r.stderr


def test_missing_camera_keeps_the_daemon_up_and_says_why(tmp_path: Path) -> None:
    d = DaemonProcess(f"replay://{tmp_path}/no-such-take")
    try:
        d.wait_ready(processed=False)
        with client(d.port) as s:
            health = None
            for _ in range(100):
                health, _ = get_json(s, "ringloc/cam0/health", timeout=1.0)
                if health is not None and health["state"] == "camera_offline":
                    break
        assert health is not None and health["state"] == "camera_offline"
        assert "no-such-take" in health["reason"] and health["last_error"] is not None
        code, _, _ = d.terminate()
        assert code == 0
    finally:
        if d.proc.poll() is None:
            d.proc.kill()
