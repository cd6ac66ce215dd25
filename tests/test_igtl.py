"""The OpenIGTLink bridge: its messages, its fan-out server, and ``ringlocd igtl`` as a process
beside a daemon, read by two clients not written here: pyigtl's and a receiver compiled against the
reference C++ library (Debian's libopenigtlink-dev; ``./dev test`` installs it)."""

from __future__ import annotations

import os
import queue
import shutil
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyigtl
import pytest
from pyigtl.messages import CRC64

from ringlocd.drivers.sim.params import SimParams
from ringlocd.drivers.sim.scene import build_scene
from ringlocd.service.igtl.messages import (
    HEADER,
    MAX_CLIENT_BODY,
    Names,
    ProtocolError,
    Reader,
    Status,
    check_poses,
    frame_messages,
    status_message,
    status_of_health,
)
from ringlocd.service.igtl.server import FanOutServer

from .daemon_util import DaemonProcess, free_port

RECEIVER_SRC = Path(__file__).parent / "igtl" / "receiver.cxx"
SIM = "sim://?seed=31&rings=2&distractors=1&tilt_deg=15&clock=virtual"


def _poses(markers: list[dict[str, Any]], depth_ns: int = 1_700_000_000_123_456_789) -> dict:
    return {
        "schema": "ringloc.poses/1",
        "camera_id": "cam0",
        "seq": 7,
        "stamps_ns": {"gray": depth_ns - 1, "depth": depth_ns, "ready": 0, "published": 0},
        "markers": markers,
    }


def _marker(i: int, entry: list[float], normal: list[float] | None) -> dict[str, Any]:
    return {"id": i, "entry_point_mm": entry, "normal": normal, "r95_mm": 0.2}


def _unpack(data: bytes) -> list[pyigtl.MessageBase]:
    """Split a byte stream into messages with pyigtl's own header parser and bodies."""
    out = []
    while data:
        head = pyigtl.MessageBase.parse_header(data[:58])
        body = data[58 : 58 + head["body_size"]]
        msg = pyigtl.MessageBase.create_message(head["message_type"]) or pyigtl.MessageBase()
        msg.unpack(head, body)
        msg._crc_ok = struct.unpack(">Q", data[50:58])[0] == CRC64(body)
        out.append(msg)
        data = data[58 + head["body_size"] :]
    return out


# --- messages ------------------------------------------------------------------------------------
def test_a_frame_becomes_transforms_with_z_along_the_normal_and_one_point_message() -> None:
    normal = np.array([0.3, -0.2, -0.9])
    normal /= np.linalg.norm(normal)
    doc = _poses([_marker(4, [10.0, -5.0, 400.0], list(normal)), _marker(9, [1, 2, 3], None)])
    check_poses(doc)
    transforms, point = frame_messages(doc, Names("cam0", several=False))
    msgs = _unpack(b"".join(transforms) + point)
    assert [m.message_type for m in msgs] == ["TRANSFORM", "POINT"]  # no normal: POINT only
    tf, pt = msgs
    assert all(m._crc_ok and m.header_version == 1 for m in msgs)
    assert tf.device_name == "Ring4ToCamera"
    assert tf.timestamp == pytest.approx(1_700_000_000.123456789, abs=1e-6)  # the depth stamp
    rot = np.asarray(tf.matrix)[:3, :3]
    np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-6)
    assert np.linalg.det(rot) == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(rot[:, 2], normal, atol=1e-6)
    assert abs(rot[1, 0]) < 0.25 and rot[0, 0] > 0.9  # x: the camera's x in the ring plane
    np.testing.assert_allclose(np.asarray(tf.matrix)[:3, 3], [10.0, -5.0, 400.0], atol=1e-4)
    assert pt.device_name == "RingEntryPoints" and pt.names == ["Ring4", "Ring9"]
    np.testing.assert_allclose(pt.positions, [[10.0, -5.0, 400.0], [1, 2, 3]], atol=1e-4)
    assert pt.diameters == pytest.approx([0.4, 0.4])  # the 95 % sphere
    assert pt.owners == ["cam0", "cam0"]


def test_a_frame_without_rings_is_an_empty_point_message() -> None:
    transforms, point = frame_messages(_poses([]), Names("cam0", several=False))
    (msg,) = _unpack(point)
    assert transforms == [] and msg.message_type == "POINT" and msg.positions == []


def test_names_carry_the_camera_id_for_several_cameras_and_stay_within_20_bytes() -> None:
    names = Names("left", several=True)
    assert (names.transform(3), names.points, names.status) == (
        "Ring3Toleft",
        "leftEntryPoints",
        "left",
    )
    assert names.too_long() is None
    assert Names("operating-room-cam-12", several=True).too_long() is not None


@pytest.mark.parametrize(
    ("doc", "why"),
    [
        ({"schema": "other"}, "not a ringloc.poses/1"),
        ({**_poses([]), "stamps_ns": {"depth": -3}}, "stamps_ns.depth"),
        (_poses([_marker(1, [1.0, float("nan"), 3.0], None)]), "markers[0].entry_point_mm"),
        (_poses([_marker(1, [1.0, 2.0], None)]), "markers[0].entry_point_mm"),
        (_poses([_marker(1, [1, 2, 3], [0.0, 0.0, 0.0])]), "markers[0].normal"),
        (_poses([{"id": "a", "entry_point_mm": [1, 2, 3]}]), "markers[0].id"),
    ],
)
def test_poses_the_bridge_cannot_use_are_refused_by_field(doc: dict, why: str) -> None:
    with pytest.raises(ValueError, match=why.replace("[", r"\[").replace("]", r"\]")):
        check_poses(doc)


def test_health_states_map_to_status_codes() -> None:
    assert status_of_health({"state": "ok", "reason": ""}) == Status(1, "ok", "")
    assert status_of_health({"state": "degraded", "reason": "bad frame"}).code == 1
    assert status_of_health({"state": "camera_offline", "reason": "unplugged"}) == Status(
        16, "camera_offline", "unplugged"
    )
    assert status_of_health({"state": "stopping", "reason": "signal"}).code == 19
    assert status_of_health({"state": "starting", "reason": ""}).code == 13


def _header(kind: bytes, size: int, crc: int = 0, version: int = 1, device: bytes = b"x") -> bytes:
    return HEADER.pack(version, kind, device, 0, 0, size, crc)


@pytest.mark.parametrize(
    ("data", "why"),
    [
        (b"GET /index.html HTTP/1.1\r\nHost: x\r\n\r\n" + bytes(30), "header version"),
        (_header(b"GET_STATUS", 0, version=9), "header version 9"),
        (_header(b"FOOBAR", 0), "unknown message type 'FOOBAR'"),
        (_header(b"get_status", 0), "not an OpenIGTLink type name"),
        (_header(b"IMAGE", MAX_CLIENT_BODY + 1), "body of 65537 bytes"),
        (_header(b"STRING", 4, crc=1) + b"abcd", "CRC mismatch"),
        (_header(b"GET_\xff", 0), "message type is not text"),
    ],
)
def test_the_reader_refuses_malformed_client_input(data: bytes, why: str) -> None:
    with pytest.raises(ProtocolError, match=why):
        Reader().feed(data)


def test_the_reader_reassembles_split_messages_and_checks_their_crc() -> None:
    body = b"\x00\x03hi"
    msg = _header(b"GET_STATUS", 0) + _header(b"STRING", len(body), crc=CRC64(body)) + body
    reader = Reader()
    got = [m for i in range(0, len(msg), 7) for m in reader.feed(msg[i : i + 7])]
    assert [(m.type, m.body) for m in got] == [("GET_STATUS", b""), ("STRING", body)]


# --- the fan-out server, in process
class _Served:
    def __init__(self, **kw: Any) -> None:
        self.greeting = [status_message(Status(1, "ok", "hello"), "cam0", 1.0)]
        self.server = FanOutServer("127.0.0.1", 0, lambda: self.greeting, lambda m: [], **kw)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.server.serve, args=(self.stop,))
        self.thread.start()

    def connect(self, rcvbuf: int | None = None) -> socket.socket:
        s = socket.socket()
        if rcvbuf:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        s.connect(self.server.address)
        return s

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)


@pytest.fixture
def served() -> Iterator[_Served]:
    # Room for a reader starved for a second on a loaded machine; the stalled client (4 KiB of
    # receive window) still runs out of it within a few seconds.
    s = _Served(max_buffer=1024 * 1024, stall_s=1.0)
    try:
        yield s
    finally:
        s.close()


def _read_messages(sock: socket.socket, n: int, timeout: float = 10.0) -> list[Any]:
    sock.settimeout(timeout)
    data = b""
    msgs: list[Any] = []
    while len(msgs) < n:
        chunk = sock.recv(65536)
        if not chunk:
            break
        data += chunk
        while len(data) >= 58:
            size = pyigtl.MessageBase.parse_header(data[:58])["body_size"]
            if len(data) < 58 + size:
                break
            msgs += _unpack(data[: 58 + size])
            data = data[58 + size :]
    return msgs


def test_every_reader_gets_every_message_in_order_and_a_stalled_client_is_dropped(
    served: _Served,
) -> None:
    readers = [served.connect() for _ in range(3)]
    stalled = served.connect(rcvbuf=4096)  # connects, then never reads
    for r in readers:
        assert _read_messages(r, 1)[0].device_name == "cam0"  # the greeting, at once
    n = 3000
    got: list[list[Any]] = [[] for _ in readers]
    threads = [
        threading.Thread(target=lambda i=i: got[i].extend(_read_messages(readers[i], n)))
        for i in range(len(readers))
    ]
    for t in threads:
        t.start()
    for seq in range(n):
        served.server.broadcast([status_message(Status(1, "ok", str(seq)), "cam0", seq)])
        if seq % 100 == 0:
            time.sleep(0.01)
    for t in threads:
        t.join(20)
    for msgs in got:
        assert [int(m.timestamp) for m in msgs] == list(range(n))
    deadline = time.monotonic() + 5
    while served.server.dropped < 1 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert served.server.dropped == 1 and served.server.client_count == 3
    stalled.settimeout(5)
    with pytest.raises(ConnectionResetError):  # reset, not closed: a FIN would queue behind
        while stalled.recv(65536):  # what it never read
            pass


@pytest.mark.parametrize(
    "garbage",
    [
        b"\x16\x03\x01\x02\x00" + os.urandom(200),  # a TLS hello
        _header(b"BOGUS", 0),
        _header(b"IMAGE", 10**12),
    ],
)
def test_garbage_closes_that_connection_only(served: _Served, garbage: bytes) -> None:
    good, bad = served.connect(), served.connect()
    _read_messages(good, 1)
    _read_messages(bad, 1)
    bad.sendall(garbage)
    bad.settimeout(5)
    assert bad.recv(100) == b""  # closed
    served.server.broadcast([status_message(Status(1, "ok", "after"), "cam0", 2.0)])
    assert _read_messages(good, 1)[0].timestamp == 2.0
    assert served.server.client_count == 1


# --- ringlocd igtl as a process beside the daemon ------------------------------------------------
@pytest.fixture(scope="module")
def receiver(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The C++ receiving client, compiled against the reference OpenIGTLink library."""
    cxx = shutil.which("g++")
    assert cxx and Path("/usr/include/openigtlink").is_dir(), (
        "needs g++ and libopenigtlink-dev: ./dev test installs them as root"
    )
    exe = tmp_path_factory.mktemp("igtl") / "receiver"
    subprocess.run(
        [cxx, "-O1", "-I/usr/include/openigtlink", str(RECEIVER_SRC), "-lOpenIGTLink", "-o", exe],
        check=True,
        capture_output=True,
    )
    return exe


class BridgeProcess:
    """``ringlocd igtl`` in a subprocess."""

    def __init__(self, zenoh_port: int, camera_id: str = "cam0") -> None:
        self.port = free_port()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "ringlocd", "igtl", "--listen", f"127.0.0.1:{self.port}",
             "--camera-id", camera_id, "--connect", f"tcp/127.0.0.1:{zenoh_port}"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )  # fmt: skip
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", self.port)) == 0:
                    return
            assert self.proc.poll() is None, self.proc.communicate()[1]
            time.sleep(0.1)
        raise AssertionError("the bridge did not listen")

    def terminate(self) -> tuple[int, float, str]:
        t0 = time.monotonic()
        self.proc.send_signal(signal.SIGTERM)
        try:
            _, err = self.proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _, err = self.proc.communicate()
        return self.proc.returncode, time.monotonic() - t0, err


class Receiver:
    """The C++ client, its lines read as they come, each with its arrival time."""

    def __init__(self, exe: Path, port: int, seconds: float) -> None:
        self.proc = subprocess.Popen(
            [str(exe), "127.0.0.1", str(port), str(seconds)], stdout=subprocess.PIPE, text=True
        )
        self.lines: queue.Queue[tuple[float, list[str]]] = queue.Queue()
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put((time.monotonic(), line.split(" ", 5)))

    def until(self, predicate: Any, timeout: float) -> tuple[float, list[str]]:
        deadline = time.monotonic() + timeout
        while True:
            at, words = self.lines.get(timeout=max(0.01, deadline - time.monotonic()))
            if predicate(words):
                return at, words


@pytest.fixture
def daemon_and_bridge() -> Iterator[tuple[DaemonProcess, BridgeProcess]]:
    daemon = DaemonProcess(SIM, camera_id="cam0")
    bridge = None
    try:
        daemon.wait_ready()
        bridge = BridgeProcess(daemon.port)
        yield daemon, bridge
    finally:
        for p in (bridge, daemon):
            if p is not None and p.proc.poll() is None:
                p.terminate()


@pytest.mark.slow
def test_slicer_style_clients_see_the_rings_where_they_are(
    daemon_and_bridge: tuple[DaemonProcess, BridgeProcess], receiver: Path
) -> None:
    _, bridge = daemon_and_bridge
    truth = build_scene(SimParams(seed=31, rings=2, distractors=1, tilt_deg=15)).truth().markers
    client = pyigtl.OpenIGTLinkClient("127.0.0.1", bridge.port)
    cpp = Receiver(receiver, bridge.port, 45.0)  # outlives every wait below
    try:
        got = client.wait_for_message("Ring1ToCamera", timeout=20)
        first = cpp.until(lambda w: True, 5)[1]
        # The C++ client may connect before or after the first frame, so its greeting may
        # already say OK; otherwise an OK STATUS must follow.
        if first[0] != "STATUS" or first[3] != "1":
            cpp.until(lambda w: w[0] == "STATUS" and w[3] == "1", 20)
        lines: list[list[str]] = []
        while len([w for w in lines if w[0] == "POINT"]) < 2:
            lines.append(cpp.until(lambda w: True, 20)[1])
    finally:
        client.stop()
        cpp.proc.terminate()
    assert got is not None  # pyigtl's client reads the TRANSFORM
    assert first[:2] == ["STATUS", "cam0"]  # a new client hears the state at once
    assert all(w[0] != "BADCRC" for w in lines)
    transforms = [w for w in lines if w[0] == "TRANSFORM"]
    assert {w[1] for w in transforms} >= {"Ring1ToCamera", "Ring2ToCamera"}
    for line in transforms:
        nums = np.array(" ".join(line[2:]).split(), dtype=float)
        stamp, m = nums[0], nums[1:].reshape(4, 3)  # columns: x, y, z axes, translation
        assert stamp > 1.6e9  # the frame's own CLOCK_REALTIME stamp
        err = [np.linalg.norm(m[3] - t.entry_point_mm) for t in truth]
        j = int(np.argmin(err))
        assert err[j] < 0.5
        cos = float(np.dot(m[2], truth[j].normal))
        assert abs(cos) > np.cos(np.deg2rad(3.0))  # z is the ring's axis
    for line in (w for w in lines if w[0] == "POINT"):
        nums = " ".join(line[2:]).split()
        assert nums[1] == "2" and {nums[2], nums[6]} == {"Ring1", "Ring2"}


@pytest.mark.slow
def test_status_says_so_within_a_second_when_the_daemon_goes_and_the_bridge_stops_cleanly(
    daemon_and_bridge: tuple[DaemonProcess, BridgeProcess], receiver: Path
) -> None:
    daemon, bridge = daemon_and_bridge
    cpp = Receiver(receiver, bridge.port, 30.0)
    cpp.until(lambda w: w[0] == "TRANSFORM", 20)
    stopped = time.monotonic()
    rc, _, _ = daemon.terminate()
    assert rc == 0
    at, words = cpp.until(lambda w: w[0] == "STATUS" and w[3] != "1", 5)
    assert at - stopped < 1.0, f"STATUS came {at - stopped:.2f} s after the daemon stopped"
    assert words[4] in ("daemon_gone", "stopping"), words
    with pytest.raises(queue.Empty):  # no frame after it, and nothing stale re-sent as new
        cpp.until(lambda w: w[0] in ("TRANSFORM", "POINT"), 1.5)
    # A client that connects now gets the STATUS, and no old TRANSFORM.
    fresh = Receiver(receiver, bridge.port, 2.0)
    first = fresh.until(lambda w: True, 5)[1]
    assert first[0] == "STATUS" and first[3] != "1"
    with pytest.raises(queue.Empty):
        fresh.until(lambda w: w[0] == "TRANSFORM", 1.5)
    rc, took, err = bridge.terminate()
    assert rc == 0 and took < 2.0, err


@pytest.mark.slow
def test_the_bridge_keeps_serving_when_a_client_sends_garbage(
    daemon_and_bridge: tuple[DaemonProcess, BridgeProcess], receiver: Path
) -> None:
    _, bridge = daemon_and_bridge
    cpp = Receiver(receiver, bridge.port, 30.0)
    cpp.until(lambda w: w[0] == "TRANSFORM", 20)
    with socket.create_connection(("127.0.0.1", bridge.port)) as bad:
        bad.sendall(_header(b"BOGUS", 100) + os.urandom(100))
        bad.settimeout(5)
        while bad.recv(65536):  # the greeting, then the close
            pass
    cpp.until(lambda w: w[0] == "TRANSFORM", 10)  # the other client is untouched
    assert bridge.proc.poll() is None
    rc, _, err = bridge.terminate()
    assert rc == 0 and "dropped: sent unknown message type 'BOGUS'" in err, err


def test_a_camera_id_too_long_for_openigtlink_is_refused_at_start_or_skipped() -> None:
    from ringlocd.errors import ConfigError
    from ringlocd.service.igtl.bridge import Bridge, BridgeConfig

    with pytest.raises(ConfigError, match="over OpenIGTLink's 20 bytes"):
        Bridge(BridgeConfig(port=0, camera_id="operating-room-3-left"))
    several = Bridge(BridgeConfig(port=0, camera_id="*"))
    try:  # a camera seen on ringloc/*/poses whose names do not fit: skipped, nothing hangs
        assert several._view("operating-room-3-left") is None
        assert several._view("cam0") is not None
    finally:
        several.server.close()


def test_igtl_help_names_the_port_and_the_devices() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "ringlocd", "igtl", "--help"], capture_output=True, text=True
    ).stdout
    assert "18944" in out and "Ring<id>ToCamera" in out and "RingEntryPoints" in out


@pytest.mark.slow
def test_a_bridge_for_every_camera_waits_for_zenoh_then_follows_a_take_to_its_end(
    sim_take: Path, receiver: Path
) -> None:
    zenoh_port = free_port()
    bridge = BridgeProcess(zenoh_port, camera_id="*")  # before any daemon: systemd may do this
    daemon = None
    try:
        cpp = Receiver(receiver, bridge.port, 60.0)
        first = cpp.until(lambda w: True, 5)[1]
        assert first[:2] == ["STATUS", "ringlocd"] and first[3] == "13", first
        assert "no Zenoh peer" in first[5], first
        daemon = DaemonProcess(f"replay://{sim_take}", camera_id="take1", port=zenoh_port)
        _, tf = cpp.until(lambda w: w[0] == "TRANSFORM", 40)
        assert tf[1].endswith("Totake1")  # several cameras: the names carry the id
        # Three frames at the recorded pace, then the take ends: the camera is offline.
        _, off = cpp.until(lambda w: w[0] == "STATUS" and w[3] != "1", 20)
        assert off[1] == "take1" and off[3] == "16" and off[4] == "camera_offline", off
        # The last frame may still be in processing when the take ends (its pose is new and
        # goes out); after that, nothing is re-sent.
        time.sleep(2.0)
        while not cpp.lines.empty():
            cpp.lines.get()
        with pytest.raises(queue.Empty):
            cpp.until(lambda w: w[0] == "TRANSFORM", 1.5)
    finally:
        for p in (daemon, bridge):
            if p is not None and p.proc.poll() is None:
                p.terminate()
