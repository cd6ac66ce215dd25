"""``ringlocd igtl``: the OpenIGTLink bridge, a process of its own beside the daemon.

It subscribes to ``ringloc/<id>/poses`` and to the daemon's liveliness token ``ringloc/<id>/alive``,
asks ``ringloc/<id>/health`` twice a second, and serves OpenIGTLink clients (3D Slicer's
OpenIGTLinkIF, PLUS, anything on the reference library) on TCP, 127.0.0.1:18944 by default.

What clients get (OpenIGTLink protocol version 2, every message with its frame's own timestamp):

- TRANSFORM ``Ring<id>ToCamera`` per located ring: the entry point in mm (camera optical frame),
  its z axis the ring's normal;
- POINT ``RingEntryPoints`` per frame: every located ring, named ``Ring<id>``;
- STATUS ``<camera_id>``: the daemon's health (1 OK, 13 not ready, 16 camera not present,
  19 shutting down, 7 daemon gone or poses stopped), with the reason.

Threads and ownership:

- Zenoh's callback threads convert each ``poses`` message to packed messages, store them as the
  camera's latest frame and hand them to the server's inbox; they never wait on a client;
- the watch thread asks for health, decides each camera's STATUS and sends it when it changes;
- the server thread (``FanOutServer.serve``) owns every socket;
- the main thread waits for SIGTERM/SIGINT.

A camera's STATUS leaves OK within a second of its poses stopping: the liveliness token goes the
moment a daemon exits, and health says ``camera_offline`` at the next poll. Poses that stop with
neither (a hung daemon) count as stale after three times the pace the daemon keeps (its mode's
cycle, or slower on a slow host), at least 1 s.
A stale frame is never re-sent: a client that connects gets the latest STATUS at once, and the
latest TRANSFORMs and POINT only while they are fresh, with their own (old) timestamps.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import zenoh

from ringlocd.errors import ConfigError
from ringlocd.schema import key
from ringlocd.service.igtl.messages import (
    NOT_READY,
    OK,
    TIME_OUT,
    Incoming,
    Names,
    Status,
    check_poses,
    cycle_s,
    frame_messages,
    status_message,
    status_of_health,
)
from ringlocd.service.igtl.server import FanOutServer
from ringlocd.service.zenoh_io import client_config

log = logging.getLogger(__name__)

DEFAULT_PORT = 18944  # OpenIGTLink's registered port
HEALTH_EVERY_S = 0.5
HEALTH_TIMEOUT_S = 0.4
STALE_MIN_S = 1.0
LOG_EVERY_S = 5.0


@dataclass
class CameraFeed:
    """What the bridge knows about one camera it follows; guarded by ``Bridge._lock``."""

    names: Names
    frame: list[bytes] = field(default_factory=list)  # the latest TRANSFORMs and POINT
    frame_at: float = -1e9  # monotonic arrival of the latest poses
    interval_s: float = 0.0  # smoothed time between poses: a slow host publishes slower
    alive: bool | None = None  # liveliness token; None until first heard of
    health: dict[str, Any] | None = None
    health_at: float = -1e9
    sent: Status | None = None  # the last STATUS broadcast


@dataclass(frozen=True)
class BridgeConfig:
    """Everything ``ringlocd igtl`` needs."""

    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    camera_id: str = "cam0"
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    zenoh_config: str = ""


class Bridge:
    """Zenoh in, OpenIGTLink out."""

    def __init__(self, cfg: BridgeConfig) -> None:
        self.cfg = cfg
        self._several = cfg.camera_id == "*"
        self._lock = threading.Lock()
        self._cams: dict[str, CameraFeed] = {}
        self._stop = threading.Event()
        self._logged: dict[str, float] = {}
        self._log_lock = threading.Lock()  # its own: _once is called with or without _lock
        # Why there is no Zenoh session yet: none until one opens. A client served before the
        # first attempt fails (it may take seconds on a loaded host) is told so, not "no camera".
        self._zenoh_error: str | None = f"no Zenoh peer at {', '.join(cfg.connect)} yet"
        if not self._several:
            long = Names(cfg.camera_id, False).too_long()
            if long is not None:
                raise ConfigError(
                    f"igtl: --camera-id {cfg.camera_id!r} makes the device name {long!r}, "
                    "over OpenIGTLink's 20 bytes"
                )
            self._view(cfg.camera_id)  # its STATUS is "waiting" from the start
        try:
            self.server = FanOutServer(cfg.host, cfg.port, self._greeting, self._answer)
        except OSError as exc:
            raise ConfigError(f"igtl: cannot listen on {cfg.host}:{cfg.port}: {exc}") from None

    def stop(self, *_: object) -> None:
        """Ask the bridge to finish (safe from signal handlers)."""
        self._stop.set()

    def run(self, install_signals: bool = True) -> int:
        """Serve until stopped; 0 on a clean stop."""
        if install_signals:
            signal.signal(signal.SIGTERM, self.stop)
            signal.signal(signal.SIGINT, self.stop)
        server = threading.Thread(target=self.server.serve, args=(self._stop,), name="igtl-server")
        server.daemon = True  # a stuck client must not keep the process alive
        server.start()
        host, port = self.server.address
        log.info("igtl: serving OpenIGTLink on %s:%d", host, port)
        session = self._open_zenoh()
        if session is not None:
            self._follow(session)
        log.info("igtl: stopping")
        server.join(timeout=1.0)
        return 1 if self.server.failed else 0

    def _open_zenoh(self) -> zenoh.Session | None:
        """The Zenoh client session, retried every second until it opens or the bridge stops.

        A Zenoh client cannot open without a peer, and systemd may start the bridge before the
        daemon listens; meanwhile clients are served a STATUS that says what is missing. Once
        open, the session reconnects by itself when the daemon restarts.
        """
        where = ", ".join(self.cfg.connect)
        while not self._stop.is_set():
            try:
                session = zenoh.open(client_config(self.cfg.connect, self.cfg.zenoh_config))
            except zenoh.ZError as exc:
                with self._lock:
                    self._zenoh_error = f"no Zenoh peer at {where} yet"
                self._once("zenoh", f"igtl: cannot reach a Zenoh peer at {where}: {exc}")
                self._publish_status()
                self._stop.wait(1.0)
                continue
            with self._lock:
                self._zenoh_error = None
            return session
        return None

    def _follow(self, session: zenoh.Session) -> None:
        """Subscribe, watch health, and wait for the stop; then close the session."""
        cid = self.cfg.camera_id
        subs = [
            session.declare_subscriber(key(cid, "poses"), self._on_poses),
            session.liveliness().declare_subscriber(
                key(cid, "alive"), self._on_alive, history=True
            ),
        ]
        watch = threading.Thread(target=self._watch_loop, args=(session,), name="igtl-watch")
        watch.daemon = True
        watch.start()
        log.info("igtl: following %s", key(cid, "poses"))
        self._stop.wait()
        watch.join(timeout=1.0)
        for sub in subs:
            sub.undeclare()
        session.close()

    # --- Zenoh side (Zenoh's threads: convert, store, hand over, return) -------------------------
    def _camera_of(self, key_expr: str) -> str:
        parts = key_expr.split("/")
        return parts[1] if len(parts) >= 3 else ""

    def _view(self, cid: str) -> CameraFeed | None:
        """The camera's view, made on first sight; None (with one log line) for a camera whose
        device names would not fit OpenIGTLink's 20 bytes."""
        with self._lock:
            known = self._cams.get(cid)
        if known is not None:  # every frame after the first: no names to build and check
            return known
        names = Names(cid, self._several)
        long = names.too_long()
        if long is not None:
            self._once(cid, f"igtl: camera {cid!r} skipped: device name {long!r} > 20 bytes")
            return None
        with self._lock:
            return self._cams.setdefault(cid, CameraFeed(names))

    def _on_poses(self, sample: zenoh.Sample) -> None:
        cid = self._camera_of(str(sample.key_expr))
        try:
            doc = json.loads(sample.payload.to_bytes())
            check_poses(doc)
        except (ValueError, UnicodeDecodeError) as exc:
            self._once(f"bad:{cid}", f"igtl: poses on {sample.key_expr} skipped: {exc}")
            return
        view = self._view(cid)
        if view is None:
            return
        transforms, point = frame_messages(doc, view.names)
        frame = [*transforms, point]
        now = time.monotonic()
        # One critical section: the STATUS a frame changes goes out before the frame, and no
        # other thread's STATUS can slip between them (broadcast only queues: it never blocks).
        with self._lock:
            gap = now - view.frame_at
            if gap < 60.0:  # a restart or a long outage is not the pace
                view.interval_s = (
                    gap if view.interval_s == 0.0 else 0.8 * view.interval_s + 0.2 * gap
                )
            view.frame, view.frame_at = frame, now
            view.alive = True if view.alive is None else view.alive
            self._publish_status_locked(now)
            if view.alive is False:  # the daemon's token went: nothing after it is sent as new
                return
            self.server.broadcast(frame)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        cid = self._camera_of(str(sample.key_expr))
        view = self._view(cid)
        if view is None:
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            view.alive = alive
        log.info("igtl: daemon %s %s", cid, "up" if alive else "gone")
        self._publish_status()

    # --- status ----------------------------------------------------------------------------------
    def _status(self, view: CameraFeed, now: float) -> Status:
        cid = view.names.camera_id
        if self._zenoh_error is not None:
            return Status(NOT_READY, "no_zenoh", self._zenoh_error)
        if view.alive is False:
            return Status(TIME_OUT, "daemon_gone", f"no daemon on {key(cid, 'alive')}")
        health = view.health if now - view.health_at < 3 * HEALTH_EVERY_S else None
        if health is None:
            return Status(NOT_READY, "waiting", f"no health answer from {key(cid, 'health')}")
        status = status_of_health(health)
        # A hung daemon: liveliness and health still answer, poses do not. Three of the pace
        # the daemon keeps (its mode's cycle, or slower on a slow host), so a slow frame is not
        # an outage; the text names the limit, not the age, so the STATUS does not churn.
        pace = max(cycle_s(str(health.get("mode"))), view.interval_s)
        stale_s = max(STALE_MIN_S, 3 * pace)
        if status.code == OK and not view.frame:
            return Status(NOT_READY, "no_poses_yet", f"no poses on {key(cid, 'poses')} yet")
        if status.code == OK and now - view.frame_at > stale_s:
            return Status(
                TIME_OUT, "no_poses", f"no poses on {key(cid, 'poses')} for over {stale_s:.1f} s"
            )
        return status

    def _fresh(self, view: CameraFeed, now: float) -> bool:
        """Whether the camera's latest frame may still be given out: its STATUS would be OK."""
        return bool(view.frame) and self._status(view, now).code == OK

    def _publish_status(self) -> None:
        with self._lock:
            self._publish_status_locked(time.monotonic())

    def _publish_status_locked(self, now: float) -> None:
        """Broadcast each camera's STATUS that changed (holding ``_lock``, so the order of
        STATUS and frames on the wire is the order they were decided in)."""
        out: list[bytes] = []
        for view in self._cams.values():
            status = self._status(view, now)
            if status != view.sent:
                view.sent = status
                log.info("igtl: %s status %s: %s", view.names.camera_id, status.name, status.text)
                out.append(status_message(status, view.names.status, time.time()))
        if out:
            self.server.broadcast(out)

    def _watch_loop(self, session: zenoh.Session) -> None:
        selector = key(self.cfg.camera_id, "health")
        while not self._stop.is_set():
            started = time.monotonic()
            self._ask_health(session, selector)
            self._publish_status()
            self._stop.wait(max(0.0, HEALTH_EVERY_S - (time.monotonic() - started)))

    def _ask_health(self, session: zenoh.Session, selector: str) -> None:
        try:
            replies = session.get(selector, timeout=HEALTH_TIMEOUT_S)
            for reply in replies:
                if reply.ok is None:
                    continue
                doc = json.loads(reply.ok.payload.to_bytes())
                view = self._view(self._camera_of(str(reply.ok.key_expr)))
                if view is not None and isinstance(doc, dict):
                    with self._lock:
                        view.health, view.health_at = doc, time.monotonic()
        except (zenoh.ZError, ValueError) as exc:
            self._once("health", f"igtl: health query on {selector} failed: {exc}")

    # --- what clients get ------------------------------------------------------------------------
    def _greeting(self) -> list[bytes]:
        """A new client's first messages: every camera's STATUS, then its frame if fresh."""
        now = time.monotonic()
        out: list[bytes] = []
        with self._lock:
            if not self._cams:  # '*' before any camera: the bridge says what it waits for
                text = self._zenoh_error or f"no camera seen on {key('*', 'poses')} yet"
                out.append(
                    status_message(Status(NOT_READY, "waiting", text), "ringlocd", time.time())
                )
            for view in self._cams.values():
                status = view.sent or self._status(view, now)
                out.append(status_message(status, view.names.status, time.time()))
                if self._fresh(view, now):
                    out.extend(view.frame)
        return out

    def _answer(self, message: Incoming) -> list[bytes]:
        """GET_STATUS, GET_TRANS and GET_POINT get the latest; everything else is ignored."""
        if message.type in ("GET_STATUS", "GET_TRANS", "GET_POINT"):
            return self._greeting()
        log.debug("igtl: ignored %s from %r", message.type, message.device)
        return []

    def _once(self, kind: str, text: str) -> None:
        now = time.monotonic()
        with self._log_lock:
            if now - self._logged.get(kind, -1e9) < LOG_EVERY_S:
                return
            self._logged[kind] = now
        log.warning("%s", text)


def _listen(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) < 65536:
        raise argparse.ArgumentTypeError(f"--listen {text!r}: expected HOST:PORT")
    return host.strip("[]"), int(port)


def add_parser(sub: Any) -> None:
    """The ``igtl`` subcommand."""
    p = sub.add_parser(
        "igtl",
        help="serve ring poses to OpenIGTLink clients (3D Slicer, PLUS) on TCP",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--listen",
        type=_listen,
        default=("127.0.0.1", DEFAULT_PORT),
        metavar="HOST:PORT",
        help=f"where OpenIGTLink clients connect (default 127.0.0.1:{DEFAULT_PORT}; "
        "0.0.0.0 for every interface)",
    )
    p.add_argument(
        "--camera-id",
        default="cam0",
        metavar="ID|*",
        help="the daemon's camera id, or '*' for every camera (names then carry the id)",
    )
    p.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="EP",
        help="Zenoh endpoint of the daemon or a router, repeatable (default tcp/127.0.0.1:7447)",
    )
    p.add_argument("--zenoh-config", default="", metavar="F", help="a Zenoh JSON5 file (TLS, ACL)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run the bridge for ``args``."""
    logging.getLogger().setLevel(logging.DEBUG if args.verbose else logging.INFO)
    cfg = BridgeConfig(
        host=args.listen[0],
        port=args.listen[1],
        camera_id=args.camera_id,
        connect=tuple(args.connect or BridgeConfig.connect),
        zenoh_config=args.zenoh_config,
    )
    return Bridge(cfg).run()
