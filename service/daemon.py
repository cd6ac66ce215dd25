"""The ringlocd daemon: the thin shell around the pure pipeline.

It owns the camera, the threads, time, Zenoh and signals:

- an acquisition thread runs the two-step acquisition (or oneshot) in the current mode and hands
  each pair to a latest-wins slot, so a slow frame never builds a backlog (a newer pair replaces
  an unprocessed one and counts as dropped);
- a processing thread locates the rings, tracks their ids and publishes ``poses``;
- a query thread answers ``health``, ``latency`` and ``mode`` from channel queryables, so no user
  code runs on Zenoh's own threads;
- the main thread waits for SIGTERM/SIGINT, then stops everything within about a second.
"""

from __future__ import annotations

import contextlib
import json
import logging
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict
from typing import Any

import cv2
import numpy as np
import zenoh

from ringlocd import __version__
from ringlocd.clock import InterruptibleClock
from ringlocd.drivers import Camera, camera_for_url
from ringlocd.errors import (
    BadFrame,
    BadRecording,
    CameraError,
    CameraUnavailable,
    CaptureTimeout,
    ConfigError,
    EndOfStream,
)
from ringlocd.frames import DepthFrame, GrayFrame
from ringlocd.modes import MODES, get_mode
from ringlocd.pipeline import FrameResult, PipelineConfig, locate_pair
from ringlocd.pipeline.detect import make_detector
from ringlocd.schema import HEALTH_SCHEMA, LATENCY_SCHEMA, MODE_SCHEMA, key, poses_message
from ringlocd.service.config import DaemonConfig
from ringlocd.service.notify import Notifier
from ringlocd.service.queries import QueryRefused, mode_request, no_parameters
from ringlocd.service.stats import Counters, LatencyStats
from ringlocd.service.zenoh_io import daemon_config, query_parameters
from ringlocd.tracking import RingTracker

log = logging.getLogger(__name__)

DEGRADED_FOR_S = 10.0  # a frame error keeps health "degraded" this long
JOIN_S = 1.5  # at SIGTERM, how long the loops get to finish before the rest shuts down
LOG_EVERY_S = 5.0  # at most one log line per fault kind in this long
STALL_MIN_S = 5.0  # a loop silent this long (or 3 cycles) is reported as stalled
JSON = zenoh.Encoding.APPLICATION_JSON


_ZENOH_LOG = threading.Lock()
_zenoh_log_started = False


def _init_zenoh_log(level: str) -> None:
    """Zenoh's own log to stderr at ``level`` (RUST_LOG wins), once per process."""
    global _zenoh_log_started
    with _ZENOH_LOG:
        if not _zenoh_log_started:
            zenoh.init_log_from_env_or(level)
            _zenoh_log_started = True


class LatestSlot:
    """A one-item queue where a new item replaces an unconsumed one (latest wins)."""

    def __init__(self) -> None:
        self._item: Any = None
        self._cond = threading.Condition()

    def put(self, item: Any) -> bool:
        """Store ``item``; True if it replaced one that was never taken (a dropped frame)."""
        with self._cond:
            dropped = self._item is not None
            self._item = item
            self._cond.notify_all()
            return dropped

    def take(self, timeout: float) -> Any:
        """The item, or None after ``timeout`` seconds."""
        with self._cond:
            if self._item is None:
                self._cond.wait(timeout)
            item, self._item = self._item, None
            self._cond.notify_all()
            return item

    def wait_empty(self, timeout: float) -> None:
        """Block until the item has been taken (backpressure for sources that do not pace)."""
        with self._cond:
            if self._item is not None:
                self._cond.wait(timeout)


class Daemon:
    """One camera, one Zenoh session, under ``ringloc/<camera_id>/``."""

    def __init__(
        self, cfg: DaemonConfig, camera_factory: Callable[..., Camera] = camera_for_url
    ) -> None:
        self.cfg = cfg
        self._stop = threading.Event()
        self._camera_factory = camera_factory
        self._mode = cfg.mode
        self._state = "starting"
        self._state_reason = ""
        self._started = time.monotonic()
        self._counters = Counters()
        self._faults: dict[str, int] = {}  # errors by kind, for health
        self._logged: dict[str, tuple[float, int]] = {}  # kind -> (last logged, hidden since)
        self._notify = Notifier()
        self._beats = {"acquire": time.monotonic(), "process": time.monotonic()}
        self._first_open = threading.Event()
        self._latency = LatencyStats(window=cfg.latency_window)
        self._last_error: dict[str, Any] | None = None
        self._last_error_mono = -1e9
        self._lock = threading.Lock()
        self._slot = LatestSlot()
        self._tracker = RingTracker()
        self._camera: Camera | None = None
        self._ended = False  # a take ran out: stay offline, do not replay it again
        # Built here, before anything starts, so that a missing model stops the start (exit 2).
        self._pipeline = PipelineConfig(detector=make_detector(cfg.detector, cfg.model or None))

    # --- lifecycle -------------------------------------------------------------------------------
    def stop(self, *_: object) -> None:
        """Ask every loop to finish (safe from signal handlers and other threads)."""
        self._stop.set()

    def run(self, install_signals: bool = True) -> int:
        """Run until stopped; return the exit status (0 on a clean stop)."""
        if install_signals:
            signal.signal(signal.SIGTERM, self.stop)
            signal.signal(signal.SIGINT, self.stop)
        _init_zenoh_log(self.cfg.zenoh.log_level)
        camera = self._camera_factory(self.cfg.source, clock=InterruptibleClock(self._stop))
        self._camera = camera
        with contextlib.ExitStack() as stack:
            try:
                session = zenoh.open(daemon_config(self.cfg.zenoh))
            except zenoh.ZError as exc:
                raise ConfigError(
                    f"cannot open the Zenoh session (listen "
                    f"{', '.join(self.cfg.zenoh.listen) or '-'}, connect "
                    f"{', '.join(self.cfg.zenoh.connect) or '-'}): {exc}"
                ) from None
            stack.callback(session.close)  # zenoh-python can hang at exit unless closed
            stack.callback(camera.close)
            pubs = self._declare(session, stack)
            pool = stack.enter_context(
                ThreadPoolExecutor(self.cfg.workers, thread_name_prefix="pipeline")
            )
            log.info(
                "ringlocd %s: camera %s (%s) on %s, mode %s, listening on %s",
                __version__,
                self.cfg.camera_id,
                self.cfg.source,
                key(self.cfg.camera_id, "*"),
                self._mode,
                ", ".join(self.cfg.zenoh.listen) or "-",
            )
            threads = [
                threading.Thread(target=self._acquire_loop, args=(camera,), name="acquire"),
                threading.Thread(target=self._process_loop, args=(pubs, pool), name="process"),
                threading.Thread(
                    target=self._query_loop, args=(pubs["queryables"],), name="queries"
                ),
                threading.Thread(target=self._stats_loop, name="stats"),
                threading.Thread(target=self._watchdog_loop, name="watchdog"),
            ]
            for t in threads:
                t.daemon = True  # a thread stuck in a driver must not keep the process alive
                t.start()
            # READY once Zenoh is up and the camera has opened or been declared offline.
            self._first_open.wait(timeout=60.0)
            if not self._stop.is_set():
                self._notify.ready(self._status_line())
            self._stop.wait()
            # The token goes first: subscribers (the OpenIGTLink bridge) learn at once that no
            # more poses come, not after the loops have joined.
            pubs["alive"].undeclare()
            self._set_state("stopping", "signal")
            self._notify.stopping()
            log.info("stopping")
            self._join(threads, deadline=time.monotonic() + JOIN_S)
        log.info("stopped")
        self._notify.close()
        return 0

    @staticmethod
    def _join(threads: list[threading.Thread], deadline: float) -> None:
        """Join every loop by one deadline; name (with its stack) any that is stuck."""
        for t in threads:
            t.join(timeout=max(0.0, deadline - time.monotonic()))
        frames = sys._current_frames()
        for t in threads:
            if t.is_alive() and t.ident in frames:
                stack = "".join(traceback.format_stack(frames[t.ident]))
                log.error(
                    "thread %s did not stop within %.1f s; left behind at:\n%s",
                    t.name,
                    JOIN_S,
                    stack,
                )

    def _declare(self, session: zenoh.Session, stack: contextlib.ExitStack) -> dict[str, Any]:
        cid = self.cfg.camera_id
        poses = session.declare_publisher(key(cid, "poses"), encoding=JSON)
        stack.callback(poses.undeclare)
        preview = None
        if self.cfg.preview:
            preview = session.declare_publisher(
                key(cid, "preview"), encoding=zenoh.Encoding.IMAGE_JPEG
            )
            stack.callback(preview.undeclare)
        queryables = {}
        for leaf in ("health", "latency", "mode"):
            q = session.declare_queryable(key(cid, leaf))
            stack.callback(q.undeclare)
            queryables[leaf] = q
        token = session.liveliness().declare_token(key(cid, "alive"))
        return {"poses": poses, "preview": preview, "queryables": queryables, "alive": token}

    # --- state -----------------------------------------------------------------------------------
    def _set_state(self, state: str, reason: str = "") -> None:
        with self._lock:
            if self._state == "stopping":
                return
            # Log and notify when the state changes; a new reason in the same state (the next bad
            # frame) only updates health, or a faulty camera would flood the journal.
            changed = state != self._state
            self._state, self._state_reason = state, reason
        if changed:
            log.info("state %s%s", state, f": {reason}" if reason else "")
            self._notify.status(self._status_line())

    def _status_line(self) -> str:
        return f"{self._state}{': ' + self._state_reason if self._state_reason else ''}"[:200]

    def _beat(self, loop: str) -> None:
        self._beats[loop] = time.monotonic()

    def _wait(self, seconds: float) -> None:
        """A wall-clock wait in the acquisition loop that still counts as the loop being alive."""
        end = time.monotonic() + seconds
        while not self._stop.is_set() and time.monotonic() < end:
            self._beat("acquire")
            self._stop.wait(min(0.5, end - time.monotonic()))

    def _error(self, what: str, exc: BaseException) -> None:
        now = time.monotonic()
        with self._lock:
            self._faults[what] = self._faults.get(what, 0) + 1
            self._last_error = {"message": f"{what}: {exc}", "time_ns": time.time_ns()}
            self._last_error_mono = now
            # One line per kind every LOG_EVERY_S, so a camera sending garbage at 30 fps does not
            # flood the journal; health keeps the full counts.
            last, hidden = self._logged.get(what, (-1e9, 0))
            if now - last < LOG_EVERY_S:
                self._logged[what] = (last, hidden + 1)
                return
            self._logged[what] = (now, 0)
        log.warning("%s: %s%s", what, exc, f" (+{hidden} more since)" if hidden else "")

    def _healthy_state(self) -> None:
        # The acquisition side owns camera_offline: a frame still in processing when the camera
        # went away or the take ended must not report the camera as working again.
        if self._ended or (self._camera is not None and not self._camera.online):
            return
        recent = time.monotonic() - self._last_error_mono < DEGRADED_FOR_S
        self._set_state(
            "degraded" if recent else "ok",
            self._last_error["message"] if recent and self._last_error else "",
        )

    # --- acquisition -----------------------------------------------------------------------------
    def _reopen(self, camera: Camera, backoff: float) -> float:
        """Try to open the camera; on failure wait out ``backoff`` and return the next one."""
        try:
            camera.open()
            self._first_open.set()
            return self.cfg.backoff_initial_s
        except (CameraUnavailable, BadRecording, ConfigError) as exc:
            self._error("camera unavailable", exc)
            self._set_state("camera_offline", str(exc))
            self._first_open.set()
            self._wait(backoff)  # a wall-clock wait, not a loop counter
            return min(backoff * 2, self.cfg.backoff_max_s)

    def _acquire_loop(self, camera: Camera) -> None:
        backoff = self.cfg.backoff_initial_s
        while not self._stop.is_set():
            self._beat("acquire")
            if self._ended:
                self._first_open.set()
                self._wait(0.5)
                continue
            if not camera.online:
                backoff = self._reopen(camera, backoff)
                continue
            mode = self._mode
            try:
                gray, depth = camera.acquire(mode)
            except EndOfStream as exc:
                self._ended = True
                self._set_state("camera_offline", str(exc))
                continue
            except CaptureTimeout as exc:
                self._error("capture timeout", exc)
                self._healthy_state()
                continue
            except (BadFrame, BadRecording) as exc:
                self._error("bad frame", exc)  # never processed: no pose from a corrupt frame
                self._healthy_state()
                continue
            except CameraError as exc:
                self._error("camera lost", exc)
                camera.close()
                self._set_state("camera_offline", str(exc))
                continue
            self._beat("acquire")
            if self._stop.is_set():
                break  # the frame in flight is dropped: we are stopping
            with self._lock:
                self._counters.captured += 1
            # The intrinsics travel with the pair: by the time it is processed the camera may be
            # gone (and reopened with another calibration).
            if self._slot.put((gray, depth, time.time_ns(), mode, camera.intrinsics)):
                with self._lock:
                    self._counters.dropped += 1
            if not camera.realtime:
                self._slot.wait_empty(1.0)  # as fast as processing, without dropping

    # --- processing ------------------------------------------------------------------------------
    def _process_loop(self, pubs: dict[str, Any], pool: ThreadPoolExecutor) -> None:
        config = self._pipeline
        last_preview = 0.0
        while not self._stop.is_set():
            self._beat("process")
            item = self._slot.take(timeout=0.2)
            if item is None:
                continue
            gray, depth, ready_ns, _requested_mode, intrinsics = item
            try:
                result = locate_pair(gray, depth, intrinsics, config, executor=pool)
            except (BadFrame, CameraError) as exc:
                self._error("bad frame", exc)
                self._healthy_state()
                continue
            except Exception as exc:  # a pipeline bug must not stop the daemon
                log.exception("pipeline failed on frame %s", gray.seq)
                self._error("pipeline failure", exc)
                self._healthy_state()
                continue
            # The frame's own mode: a replayed take delivers what was recorded, whatever was asked.
            self._publish(pubs["poses"], gray, depth, ready_ns, gray.mode, result)
            if (
                pubs["preview"] is not None
                and time.monotonic() - last_preview >= 1.0 / self.cfg.preview_hz
            ):
                last_preview = time.monotonic()
                pubs["preview"].put(preview_jpeg(gray.image, result))
            self._healthy_state()

    def _publish(
        self,
        publisher: zenoh.Publisher,
        gray: GrayFrame,
        depth: DepthFrame,
        ready_ns: int,
        mode: str,
        result: FrameResult,
    ) -> None:
        ids = self._tracker.update(result.markers)
        published_ns = time.time_ns()
        latency = dict(result.latency_ms)
        latency["end_to_end"] = round((published_ns - ready_ns) / 1e6, 3)
        msg = poses_message(
            camera_id=self.cfg.camera_id,
            seq=depth.seq,
            mode=mode,
            gray_ns=gray.stamp_ns,
            depth_ns=depth.stamp_ns,
            ready_ns=ready_ns,
            published_ns=published_ns,
            result=result,
            ids=ids,
            latency_ms=latency,
        )
        publisher.put(json.dumps(msg).encode())
        self._latency.add(latency)
        with self._lock:
            self._counters.processed += 1
            self._counters.rejected += len(result.rejected)

    # --- queries ---------------------------------------------------------------------------------
    def _query_loop(self, queryables: dict[str, zenoh.Queryable]) -> None:
        handlers = {"health": self._on_health, "latency": self._on_latency, "mode": self._on_mode}
        while not self._stop.is_set():
            served = False
            for leaf, q in queryables.items():
                query = q.try_recv()
                if query is None:
                    continue
                served = True
                try:
                    handlers[leaf](query)
                except QueryRefused as why:
                    self._refuse(query, str(why))
                except Exception as exc:  # one bad query must not stop the loop
                    log.exception("query on %s failed", leaf)
                    query.reply_err(json.dumps({"error": f"internal error: {exc}"}).encode())
                finally:
                    query.drop()
            if not served:
                self._stop.wait(0.005)

    def _reply(self, query: zenoh.Query, leaf: str, doc: dict[str, Any]) -> None:
        # On our own key: a query on ringloc/*/health must learn which camera answered.
        query.reply(key(self.cfg.camera_id, leaf), json.dumps(doc).encode(), encoding=JSON)

    @staticmethod
    def _refuse(query: zenoh.Query, message: str) -> None:
        query.reply_err(json.dumps({"error": message}).encode(), encoding=JSON)

    def health(self) -> dict[str, Any]:
        """The ``health`` document."""
        cam = self._camera
        camera: dict[str, Any] = {
            "id": self.cfg.camera_id,
            "source": self.cfg.source,
            "online": bool(cam and cam.online),
        }
        if cam is not None and cam.online:
            with contextlib.suppress(CameraError):
                camera["intrinsics"] = asdict(cam.intrinsics)
        stalled = self._stalled() if self._state in ("ok", "degraded") else None
        with self._lock:
            return {
                "schema": HEALTH_SCHEMA,
                "state": "degraded" if stalled else self._state,
                "reason": stalled or self._state_reason,
                "camera": camera,
                "uptime_s": round(time.monotonic() - self._started, 3),
                # errors is the sum over kinds, not a counter of its own
                "frames": asdict(self._counters) | {"errors": sum(self._faults.values())},
                "faults": dict(self._faults),
                "last_error": self._last_error,
                "mode": self._mode,
                "detector": self._detector_info(),
                "version": __version__,
            }

    def _detector_info(self) -> dict[str, str]:
        det = self._pipeline.detector
        path = getattr(det, "path", None)
        return {"name": det.name} | ({"model": str(path)} if path is not None else {})

    def _on_health(self, query: zenoh.Query) -> None:
        no_parameters(str(query.key_expr), query_parameters(query))
        self._reply(query, "health", self.health())

    def _on_latency(self, query: zenoh.Query) -> None:
        no_parameters(str(query.key_expr), query_parameters(query))
        self._reply(
            query,
            "latency",
            {
                "schema": LATENCY_SCHEMA,
                "camera_id": self.cfg.camera_id,
                "window": self.cfg.latency_window,
                **self._latency.report(),
            },
        )

    def _on_mode(self, query: zenoh.Query) -> None:
        wanted = mode_request(query_parameters(query))
        if wanted is not None and wanted != self._mode:
            log.info("mode %s -> %s (by query)", self._mode, wanted)
            self._mode = wanted
        self._reply(
            query,
            "mode",
            {
                "schema": MODE_SCHEMA,
                "camera_id": self.cfg.camera_id,
                "mode": self._mode,
                "modes": list(MODES),
            },
        )

    # --- watchdog --------------------------------------------------------------------------------
    def _stalled(self) -> str | None:
        """Which loop has not made progress for longer than it may, if any."""
        mode = get_mode(self._mode)
        limits = {"acquire": max(3 * mode.cycle_s, STALL_MIN_S), "process": STALL_MIN_S}
        now = time.monotonic()
        for loop, limit in limits.items():
            if now - self._beats[loop] > limit:
                return f"{loop} loop stalled for {now - self._beats[loop]:.1f} s"
        return None

    def _watchdog_loop(self) -> None:
        """WATCHDOG=1 at half the systemd interval, only while both loops make progress."""
        period = self._notify.watchdog_s
        if period is None:
            return
        withheld = False
        while not self._stop.wait(period / 2):
            age = time.monotonic() - min(self._beats.values())
            if age < period:
                self._notify.watchdog()
                withheld = False
            elif not withheld:
                withheld = True
                log.error("watchdog withheld: %s", self._stalled() or "a loop is late")

    # --- stats -----------------------------------------------------------------------------------
    def _stats_loop(self) -> None:
        while not self._stop.wait(self.cfg.stats_interval_s):
            h = self.health()
            e2e = self._latency.report()["recent"].get("end_to_end", {})
            log.info(
                "stats: state=%s mode=%s captured=%d processed=%d dropped=%d rejected=%d "
                "errors=%d e2e_p50=%.1fms e2e_p99=%.1fms",
                h["state"],
                h["mode"],
                h["frames"]["captured"],
                h["frames"]["processed"],
                h["frames"]["dropped"],
                h["frames"]["rejected"],
                h["frames"]["errors"],
                e2e.get("p50", float("nan")),
                e2e.get("p99", float("nan")),
            )


def preview_jpeg(gray: np.ndarray, result: FrameResult) -> bytes:
    """The gray image with located rings (green) and rejected ROIs (red), as JPEG."""
    img = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
    for m in result.markers:
        x, y, w, h = m.roi
        cv2.rectangle(img, (x, y), (x + w, y + h), (0, 200, 0), 2)
    for r in result.rejected:
        x, y, w, h = r.roi
        cv2.rectangle(img, (x, y), (x + w, y + h), (0, 0, 230), 1)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])
    return buf.tobytes() if ok else b""
