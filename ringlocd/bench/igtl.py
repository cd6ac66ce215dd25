"""``ringlocd bench igtl``, and the OpenIGTLink leg of ``bench daemon``.

The load run: a synthetic publisher in this process plays a daemon on Zenoh (poses of 4 rings at
30 Hz, a health queryable, the liveliness token); ``ringlocd igtl`` runs as a subprocess; ten
clients connect, one of which never reads. Every live client must receive every frame's POINT
message, in order, and the stalled one must be dropped without slowing the others. The bridge's
RSS is read from /proc every second: it must stay flat.

Both benches read the wire with ``Listener``, a plain socket and pyigtl's header parser.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyigtl

from ringlocd.bench.daemon import rss_mb
from ringlocd.progress import Progress

HZ = 30.0
CLIENTS = 10
RINGS = 4
HEADER = 58


@dataclass
class Arrival:
    """One message as a client got it."""

    type: str
    device: str
    stamp_s: float
    arrival_ns: int


@dataclass
class Listener:
    """An OpenIGTLink client on its own thread that records every message's arrival."""

    port: int
    read: bool = True  # False: connect and never read (a stalled client)
    arrivals: list[Arrival] = field(default_factory=list)
    closed_by_server: bool = False
    _stop: threading.Event = field(default_factory=threading.Event)

    def start(self) -> Listener:
        self.sock = socket.socket()
        if not self.read:  # before connecting: the window is agreed at the handshake
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        self.sock.settimeout(10)
        self.sock.connect(("127.0.0.1", self.port))
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()
        return self

    def _loop(self) -> None:
        if not self.read:
            self._stop.wait()
            return
        self.sock.settimeout(0.2)
        buf = b""
        while not self._stop.is_set():
            try:
                chunk = self.sock.recv(1 << 16)
            except TimeoutError:
                continue
            except OSError:
                chunk = b""
            if not chunk:
                self.closed_by_server = True
                return
            now = time.time_ns()
            buf += chunk
            while len(buf) >= HEADER:
                head = pyigtl.MessageBase.parse_header(buf[:HEADER])
                end = HEADER + head["body_size"]
                if len(buf) < end:
                    break
                self.arrivals.append(
                    Arrival(head["message_type"], head["device_name"], head["timestamp"], now)
                )
                buf = buf[end:]

    def stalled_was_dropped(self) -> bool:
        """For a stalled client: whether the server has closed the connection (polled, without
        reading: a read would make it a reader)."""
        poller = select.poll()
        poller.register(self.sock, select.POLLRDHUP | select.POLLHUP | select.POLLERR)
        return bool(poller.poll(0))

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(2)
        self.sock.close()


@contextlib.contextmanager
def bridge(zenoh_port: int, camera_id: str, log_path: Path) -> Iterator[tuple[int, int]]:
    """``ringlocd igtl`` beside a daemon on ``zenoh_port``: yields (its pid, its TCP port)."""
    from ringlocd.service.zenoh_io import free_local_port

    port = free_local_port()
    cmd = [sys.executable, "-m", "ringlocd", "igtl", "--listen", f"127.0.0.1:{port}",
           "--camera-id", camera_id, "--connect", f"tcp/127.0.0.1:{zenoh_port}"]  # fmt: skip
    with log_path.open("w") as log:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=log)
        try:
            deadline = time.monotonic() + 30
            while True:
                with socket.socket() as s:
                    if s.connect_ex(("127.0.0.1", port)) == 0:
                        break
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"ringlocd igtl did not listen: see {log_path}")
                time.sleep(0.1)
            yield proc.pid, port
        finally:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _percentiles(values: list[float]) -> dict[str, float]:
    a = np.array(values) if values else np.array([np.nan])
    return {
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "max": float(np.max(a)),
    }


def latency_beside(zenoh: list[tuple[int, int, int]], got: list[Arrival]) -> dict[str, Any]:
    """End-to-end latency to an OpenIGTLink client, and what the bridge adds to Zenoh's.

    ``zenoh`` holds (depth stamp, ready, arrival at a Zenoh subscriber) in ns per message;
    ``got`` are the client's arrivals. A POINT's timestamp is its frame's depth stamp (to well
    under a microsecond through OpenIGTLink's 32.32 fixed point); a looped take repeats stamps,
    so each POINT pairs with the Zenoh arrival of that stamp nearest to it in time.
    """
    by_us: dict[int, list[tuple[int, int]]] = {}
    for depth_ns, ready_ns, zenoh_ns in zenoh:
        by_us.setdefault(round(depth_ns / 1000), []).append((ready_ns, zenoh_ns))
    e2e, added = [], []
    for a in got:
        if a.type != "POINT":
            continue
        us = round(a.stamp_s * 1e6)
        near = [m for k in (us - 1, us, us + 1) for m in by_us.get(k, [])]
        if not near:
            continue
        ready_ns, zenoh_ns = min(near, key=lambda m: abs(a.arrival_ns - m[1]))
        e2e.append((a.arrival_ns - ready_ns) / 1e6)
        added.append((a.arrival_ns - zenoh_ns) / 1e6)
    return {
        "frames": len(e2e),
        "end_to_end_ms": _percentiles(e2e),
        "bridge_adds_ms": _percentiles(added),
    }


class SyntheticDaemon:
    """A Zenoh peer that publishes what a daemon would: poses at ``hz``, health, liveliness."""

    def __init__(self, port: int, camera_id: str = "bench", hz: float = HZ) -> None:
        import zenoh

        from ringlocd.schema import HEALTH_SCHEMA, key
        from ringlocd.service.config import ZenohSettings
        from ringlocd.service.zenoh_io import daemon_config

        self.hz, self.camera_id, self.key = hz, camera_id, key
        self.session = zenoh.open(daemon_config(ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",))))
        self.pub = self.session.declare_publisher(key(camera_id, "poses"))
        self.token = self.session.liveliness().declare_token(key(camera_id, "alive"))
        health = {"schema": HEALTH_SCHEMA, "state": "ok", "reason": "", "mode": "oneshot"}

        def on_health(query: Any) -> None:
            query.reply(key(camera_id, "health"), json.dumps(health).encode())

        self.queryable = self.session.declare_queryable(key(camera_id, "health"), on_health)
        self.published: list[int] = []  # depth stamps, in order

    def publish(self, seq: int) -> None:
        """One frame of RINGS rings on a slow circle (stamps: now)."""
        now = time.time_ns()
        a = seq / 300.0
        markers = [
            {
                "id": i + 1,
                "entry_point_mm": [40.0 * np.cos(a + i), 30.0 * np.sin(a + i), 400.0 + i],
                "normal": [0.0, 0.0, -1.0],
                "top_centre_mm": None,
                "quality": {"method": "refined"},
                "cov_mm2": None,
                "r95_mm": 0.2,
            }
            for i in range(RINGS)
        ]
        msg = {
            "schema": "ringloc.poses/1",
            "camera_id": self.camera_id,
            "seq": seq,
            "mode": "oneshot",
            "stamps_ns": {"gray": now, "depth": now, "ready": now, "published": now},
            "frame_id": f"{self.camera_id}_optical",
            "markers": markers,
            "rejected": [],
            "latency_ms": {"total": 0.0, "end_to_end": 0.0},
        }
        self.pub.put(json.dumps(msg).encode())
        self.published.append(now)

    def close(self) -> None:
        for thing in (self.queryable, self.token, self.pub):
            thing.undeclare()
        self.session.close()


def _in_order(got: list[Arrival], published: list[int]) -> tuple[int, int, bool]:
    """(frames received, published frames it never got, whether they came in publishing order).

    Matched by timestamp: a POINT carries its frame's depth stamp, to within a microsecond.
    """
    stamps = [a.stamp_s * 1e6 for a in got if a.type == "POINT"]
    want = [ns / 1000 for ns in published]
    i = missing = 0
    for w in want:  # both in publishing order when nothing was reordered
        if i < len(stamps) and abs(stamps[i] - w) <= 2.0:
            i += 1
        else:
            missing += 1
    ordered = i == len(stamps) and all(b > a for a, b in itertools.pairwise(stamps))
    return len(stamps), missing, ordered


def run(duration_s: float = 600.0, progress: bool = True, out_dir: Path | None = None) -> dict:
    """The load run: 30 Hz, ten clients for ``duration_s``, one of them stalled."""
    from ringlocd.service.zenoh_io import free_local_port

    zport = free_local_port()
    source = SyntheticDaemon(zport)
    rss: list[tuple[float, float]] = []
    log_dir = Path(out_dir) if out_dir is not None else Path(tempfile.gettempdir())
    log_dir.mkdir(parents=True, exist_ok=True)
    log_path = log_dir / f"bench-igtl-{os.getpid()}.log"
    try:
        with bridge(zport, "bench", log_path) as (pid, port):
            time.sleep(1.0)  # the bridge's session and subscription settle
            clients = [Listener(port, read=i != CLIENTS - 1).start() for i in range(CLIENTS)]
            time.sleep(0.5)
            bar = Progress(int(duration_s), "bench igtl", enabled=progress)
            t0 = time.monotonic()
            seq, next_rss = 0, t0
            dropped_after: float | None = None
            while (now := time.monotonic()) - t0 < duration_s:
                source.publish(seq)
                seq += 1
                if now >= next_rss:
                    rss.append((round(now - t0, 1), rss_mb(pid)))
                    next_rss += 1.0
                    bar.update(int(now - t0) - bar.done)
                    if dropped_after is None and clients[-1].stalled_was_dropped():
                        dropped_after = now - t0
                time.sleep(max(0.0, t0 + seq / HZ - time.monotonic()))
            time.sleep(1.0)  # the last frames reach the clients
            for c in clients:
                c.stop()
            bar.update(bar.total - bar.done)
    finally:
        source.close()
    live = clients[:-1]
    per_client = [_in_order(c.arrivals, source.published) for c in live]
    return _report(duration_s, source.published, live, per_client, rss, dropped_after, log_path)


def _report(
    duration_s: float,
    published: list[int],
    live: list[Listener],
    per_client: list[tuple[int, int, bool]],
    rss: list[tuple[float, float]],
    dropped_after: float | None,
    log_path: Path,
) -> dict[str, Any]:
    mbs = np.array([m for _, m in rss]) if rss else np.array([np.nan])
    ts = np.array([t for t, _ in rss]) if rss else np.array([0.0])
    steady = ts >= min(30.0, ts[-1] / 3)  # start-up is not growth
    slope = (
        float(np.polyfit(ts[steady], mbs[steady], 1)[0] * 60)
        if steady.sum() > 2 and np.ptp(ts[steady]) > 0
        else 0.0
    )
    return {
        "duration_s": duration_s,
        "rate_hz": HZ,
        "frames_published": len(published),
        "live_clients": len(live),
        "received": [n for n, _, _ in per_client],
        "missing": [m for _, m, _ in per_client],
        "in_order": all(o for _, _, o in per_client),
        # publish (the synthetic daemon's put) -> arrival at a client: Zenoh's hop plus the bridge
        "publish_to_client_ms": _percentiles(
            [
                (a.arrival_ns - a.stamp_s * 1e9) / 1e6
                for c in live
                for a in c.arrivals
                if a.type == "POINT"
            ]
        ),
        "closed_by_server": sum(c.closed_by_server for c in live),
        "stalled_dropped_after_s": dropped_after,
        "rss_mb": {
            "start": float(mbs[0]),
            "end": float(mbs[-1]),
            "max": float(np.max(mbs)),
            "slope_mb_per_min": slope,
        },
        "rss_series": rss,
        "log": str(log_path),
    }


def text(report: dict[str, Any]) -> str:
    """Readable summary with the issue's targets."""
    r = report["rss_mb"]
    every = all(m == 0 for m in report["missing"]) and report["closed_by_server"] == 0
    drop = report["stalled_dropped_after_s"]
    return "\n".join(
        [
            f"bench igtl: {report['frames_published']} frames at {report['rate_hz']:.0f} Hz over "
            f"{report['duration_s']:.0f} s, {report['live_clients']} reading clients + 1 stalled",
            f"  received per live client: {min(report['received'])}..{max(report['received'])}"
            f"  missing: {max(report['missing'])}  in order: {report['in_order']}"
            f"  -> every message to every live client: {'ok' if every else 'NO'}",
            f"  publish -> client (Zenoh hop + bridge + the clients' own threads): p50 "
            f"{report['publish_to_client_ms']['p50']:.2f}  p99 "
            f"{report['publish_to_client_ms']['p99']:.2f} ms",
            "  stalled client dropped after "
            + (f"{drop:.1f} s: ok" if drop is not None else "never: NO"),
            f"  bridge RSS start {r['start']:.1f} MB, end {r['end']:.1f} MB, max {r['max']:.1f} MB,"
            f" slope {r['slope_mb_per_min']:+.3f} MB/min (flat: "
            f"{'ok' if abs(r['slope_mb_per_min']) < 0.1 else 'NO'})",
        ]
    )
