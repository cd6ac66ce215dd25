"""The ops clients: ``ringlocd status``, ``latency``, ``mode`` and ``watch`` over Zenoh.

Each opens a short-lived Zenoh client session to ``--connect`` endpoints (default: the local
daemon), asks, prints, and closes the session. No answer within the timeout is an error that says
which key was asked on which endpoints.
"""

from __future__ import annotations

import contextlib
import json
import queue
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import zenoh

from ringlocd.errors import RinglocError
from ringlocd.schema import key
from ringlocd.service.zenoh_io import client_config

DEFAULT_CONNECT = ("tcp/127.0.0.1:7447",)


class NoAnswer(RinglocError):
    """No daemon answered (or the daemon refused: the message says which)."""


@contextmanager
def client_session(
    connect: Sequence[str], config_file: str = "", wait_s: float = 0.0
) -> Iterator[zenoh.Session]:
    """A Zenoh client session, closed on exit; retries for ``wait_s`` (a daemon starting up)."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            session = zenoh.open(client_config(connect, config_file))
            break
        except zenoh.ZError as exc:
            if time.monotonic() >= deadline:
                raise NoAnswer(
                    f"cannot reach a Zenoh peer at {', '.join(connect)}: {exc}"
                ) from None
            time.sleep(0.3)
    try:
        yield session
    finally:
        session.close()


def ask(
    session: zenoh.Session, selector: str, timeout_s: float, where: Sequence[str]
) -> dict[str, Any]:
    """The JSON reply to ``selector``; raises NoAnswer for silence or an error reply."""
    for reply in session.get(selector, timeout=timeout_s):
        if reply.ok is not None:
            doc: dict[str, Any] = json.loads(reply.ok.payload.to_bytes())
            return doc
        err = reply.err.payload.to_bytes().decode(errors="replace") if reply.err else "?"
        with contextlib.suppress(ValueError, AttributeError):  # the daemon sends {"error": ...}
            err = json.loads(err).get("error", err)
        raise NoAnswer(f"{selector}: the daemon refused: {err}")
    raise NoAnswer(
        f"no daemon answered {selector} via {', '.join(where)} within {timeout_s:g} s "
        "(is ringlocd running, with this --camera-id? may this client ask, under the ACL?)"
    )


def fetch(
    leaf: str,
    camera_id: str,
    connect: Sequence[str],
    timeout_s: float,
    parameters: str = "",
    config_file: str = "",
) -> dict[str, Any]:
    """Query ``ringloc/<camera_id>/<leaf>[?parameters]`` once."""
    selector = key(camera_id, leaf) + (f"?{parameters}" if parameters else "")
    with client_session(connect, config_file) as session:
        return ask(session, selector, timeout_s, connect)


def watch(
    camera_id: str,
    connect: Sequence[str],
    timeout_s: float,
    count: int | None,
    config_file: str = "",
) -> Iterator[dict[str, Any]]:
    """Yield ``poses`` messages as they arrive; NoAnswer if none comes within ``timeout_s``."""
    inbox: queue.Queue[bytes] = queue.Queue(maxsize=100)

    def on_sample(sample: zenoh.Sample) -> None:  # runs on a Zenoh thread: only hand over
        with contextlib.suppress(queue.Full):  # a stalled reader drops, Zenoh never blocks
            inbox.put_nowait(sample.payload.to_bytes())

    selector = key(camera_id, "poses")
    with client_session(connect, config_file, wait_s=timeout_s) as session:
        sub = session.declare_subscriber(selector, on_sample)
        try:
            seen = 0
            deadline = time.monotonic() + timeout_s
            while count is None or seen < count:
                try:
                    payload = inbox.get(timeout=max(0.0, deadline - time.monotonic()))
                except queue.Empty:
                    raise NoAnswer(
                        f"no poses on {selector} via {', '.join(connect)} within "
                        f"{timeout_s:g} s (is ringlocd running?)"
                    ) from None
                seen += 1
                deadline = time.monotonic() + timeout_s
                yield json.loads(payload)
        finally:
            sub.undeclare()


# --- readable output -----------------------------------------------------------------------------
def health_text(h: dict[str, Any]) -> str:
    """``ringlocd status`` without --json."""
    f = h["frames"]
    cam = h["camera"]
    lines = [
        f"ringlocd {cam['id']}: {h['state']}"
        + (f" ({h['reason']})" if h.get("reason") else "")
        + f", mode {h['mode']}, up {h['uptime_s']:.1f} s, version {h['version']}",
        f"camera:  {cam['source']}, {'online' if cam['online'] else 'offline'}",
    ]
    intr = cam.get("intrinsics")
    if intr:
        lines[-1] += f", {intr['width']}x{intr['height']}, fx {intr['fx']:.1f}"
    exp = h.get("exposure")
    if exp:
        steer = "auto" if exp["auto"] else "fixed"
        lines[-1] += f", exposure x{exp['last']:.2f} ({steer}, next x{exp['next']:.2f})"
    lines.append(
        f"frames:  captured {f['captured']}, processed {f['processed']}, "
        f"dropped {f['dropped']}, rejected ROIs {f['rejected']}, errors {f['errors']}"
    )
    err = h.get("last_error")
    if err:
        when = time.strftime("%H:%M:%S", time.localtime(err["time_ns"] / 1e9))
        lines.append(f"last error: {err['message']} ({when})")
    else:
        lines.append("last error: none")
    return "\n".join(lines)


def latency_text(doc: dict[str, Any]) -> str:
    """``ringlocd latency`` without --json."""
    lines = [f"latency of {doc['camera_id']} (ms): recent = last {doc['window']} frames"]
    lines.append(
        f"  {'stage':<11} {'p50':>8} {'p95':>8} {'p99':>8} {'max':>8}   "
        f"{'since start p50':>15} {'p99':>8} {'n':>7}"
    )
    for stage, r in doc["recent"].items():
        s = doc["since_start"].get(stage, {})
        lines.append(
            f"  {stage:<11} {r['p50']:>8.2f} {r['p95']:>8.2f} {r['p99']:>8.2f} "
            f"{r['max']:>8.2f}   {s.get('p50', 0):>15.2f} {s.get('p99', 0):>8.2f} "
            f"{s.get('n', 0):>7}"
        )
    return "\n".join(lines)


def poses_text(msg: dict[str, Any]) -> str:
    """One ``ringlocd watch`` block per message."""
    lat = msg.get("latency_ms", {})
    lines = [
        f"{msg['camera_id']} seq {msg['seq']} ({msg['mode']}): {len(msg['markers'])} ring(s),"
        f" {len(msg['rejected'])} rejected, e2e {lat.get('end_to_end', 0):.1f} ms"
    ]
    for m in msg["markers"]:
        x, y, z = m["entry_point_mm"]
        n = m["normal"] or (0.0, 0.0, 0.0)
        lines.append(
            f"  id {m['id']:>3}  entry ({x:8.2f}, {y:8.2f}, {z:8.2f}) mm  "
            f"normal ({n[0]:6.3f}, {n[1]:6.3f}, {n[2]:6.3f})"
        )
    return "\n".join(lines)
