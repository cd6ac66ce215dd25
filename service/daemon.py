"""The ringlocd daemon: the thin shell around the pure pipeline.

It owns the camera, the threads, time, Zenoh and signals:

- an acquisition thread runs the two-step acquisition (or oneshot) in the current mode and hands
  each pair to a latest-wins slot, so a slow frame never builds a backlog (a newer pair replaces
  an unprocessed one and counts as dropped);
- a processing thread locates the rings, tracks their ids and publishes ``poses``;
- a query thread answers ``health``, ``latency`` and ``mode``: the queryables' callbacks only put
  each query into one inbox, which that thread reads with a blocking receive, so no user code
  runs on Zenoh's own threads;
- the main thread waits for SIGTERM/SIGINT, then stops everything within about a second.

Ownership: only the acquisition thread touches the camera; it reports what health needs (online,
intrinsics, a take's end) as a ``CameraView`` snapshot. ``Health`` (service/health.py) holds the
state, the counters, the faults and the heartbeats; the mode is read and written under
``_mode_lock``.
"""

from __future__ import annotations

import contextlib
import faulthandler
import json
import logging
import queue
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass
from typing import Any, Generic, TypeVar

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
from ringlocd.exposure import next_exposure
from ringlocd.frames import DepthFrame, GrayFrame, Intrinsics
from ringlocd.modes import MODES, get_mode
from ringlocd.pipeline import FrameResult, PipelineConfig, locate_pair
from ringlocd.pipeline.detect import make_detector
from ringlocd.pipeline.workers import ring_processes
from ringlocd.schema import HEALTH_SCHEMA, LATENCY_SCHEMA, MODE_SCHEMA, key, poses_message
from ringlocd.service.config import DaemonConfig
from ringlocd.service.health import CameraView, Health
from ringlocd.service.notify import Notifier
from ringlocd.service.queries import QueryRefused, mode_request, no_parameters
from ringlocd.service.stats import LatencyStats
from ringlocd.service.zenoh_io import daemon_config, query_parameters
from ringlocd.tracking import RingTracker

log = logging.getLogger(__name__)

JOIN_S = 1.5  # at SIGTERM, how long the loops get to finish before the rest shuts down
# At SIGTERM, how long the whole stop may take before faulthandler writes every thread's stack
# and ends the process (exit 1): just under the unit's TimeoutStopSec=5, whose SIGKILL says
# nothing. A normal stop takes 0.5-1.4 s, also beside other work on two cores.
STOP_DEADLINE_S = 4.5
JSON = zenoh.Encoding.APPLICATION_JSON
LEAVES = ("health", "latency", "mode")  # the queryables
T = TypeVar("T")


_ZENOH_LOG = threading.Lock()
_zenoh_log_started = False


def _init_zenoh_log(level: str) -> None:
    """Zenoh's own log to stderr at ``level`` (RUST_LOG wins), once per process."""
    global _zenoh_log_started
    with _ZENOH_LOG:
        if not _zenoh_log_started:
            zenoh.init_log_from_env_or(level)
            _zenoh_log_started = True


class _RingPool:
    """The worker processes that refine the rings (``[pipeline] processes``; none at 0, and the
    rings run on the threads).

    A worker that dies (a crash in a native library, the OOM killer) breaks the pool: ``died``
    starts fresh workers after a back-off that doubles with each death in a row, and after
    GIVE_UP deaths in a row, or workers that do not start, leaves the rings on the threads for
    the rest of the run, so a ring that kills its worker every time costs frames, not the host.
    """

    GIVE_UP = 3

    def __init__(
        self,
        processes: int,
        backoff_initial_s: float,
        backoff_max_s: float,
        stop: threading.Event,
    ) -> None:
        self.processes = processes
        self.backoff = (backoff_initial_s, backoff_max_s)
        self._stop = stop
        self.executor: ProcessPoolExecutor | None = None
        self.start_error: Exception | None = None  # why the first workers did not start, if so
        self.deaths = 0  # in a row: since the last frame that was located
        self._lock = threading.Lock()  # the stop's __exit__ against a restart in progress
        self._closed = False

    def __enter__(self) -> _RingPool:
        if not self.processes or self._stop.is_set():
            return self
        try:
            self.executor = ring_processes(self.processes)
        except Exception as exc:  # noqa: BLE001 - whatever kept them from starting: go on
            # A stop during the start (systemd's SIGTERM reaches the starting workers too) ends
            # the run in order. Anything else (a broken install, TasksMax, memory) leaves the
            # rings on the threads, as died() does, and the caller counts it as a fault.
            if not self._stop.is_set():
                self.start_error = exc
        return self

    def __exit__(self, *exc: object) -> None:
        with self._lock:
            self._closed = True
            executor, self.executor = self.executor, None
        if executor is not None:
            executor.shutdown(wait=True, cancel_futures=True)

    def located(self) -> None:
        """A frame went through: the deaths before it were not in a row."""
        self.deaths = 0

    def died(self) -> str:
        """Replace the broken pool (or give up on workers); return what was done, for the log."""
        self.deaths += 1
        with self._lock:
            broken, self.executor = self.executor, None
        if broken is not None:
            broken.shutdown(wait=False, cancel_futures=True)
        if self.deaths >= self.GIVE_UP:
            return f"{self.deaths} in a row: the rings run on the threads from now on"
        wait = min(self.backoff[0] * 2 ** (self.deaths - 1), self.backoff[1])
        if self._stop.wait(wait):
            return "stopping"
        try:
            fresh = ring_processes(self.processes)
        except Exception as exc:  # noqa: BLE001 - whatever kept them from starting: go on
            return f"fresh workers did not start ({exc}): the rings run on the threads from now on"
        with self._lock:
            if self._closed:
                fresh.shutdown(wait=False, cancel_futures=True)
                return "stopping"
            self.executor = fresh
        return f"fresh workers started after {wait:.1f} s"


@dataclass(frozen=True)
class Pair:
    """One acquisition on its way from the acquisition thread to the processing thread. The
    intrinsics travel with it: by the time it is processed the camera may be gone (and reopened
    with another calibration)."""

    gray: GrayFrame
    depth: DepthFrame
    ready_ns: int  # CLOCK_REALTIME when the pair reached the daemon
    intrinsics: Intrinsics
    exposure: float = 1.0  # what the acquisition asked for (Camera.set_exposure), not what it had


@dataclass(frozen=True)
class Outlets:
    """What the daemon declared on its Zenoh session."""

    poses: zenoh.Publisher
    preview: zenoh.Publisher | None
    alive: zenoh.LivelinessToken


class LatestSlot(Generic[T]):
    """A one-item queue where a new item replaces an unconsumed one (latest wins)."""

    def __init__(self) -> None:
        self._item: T | None = None
        self._cond = threading.Condition()

    def put(self, item: T) -> bool:
        """Store ``item``; True if it replaced one that was never taken (a dropped frame)."""
        with self._cond:
            dropped = self._item is not None
            self._item = item
            self._cond.notify_all()
            return dropped

    def take(self, timeout: float) -> T | None:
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
        self._mode_lock = threading.Lock()
        self._notify = Notifier()
        self._health = Health(self._notify)
        self._first_open = threading.Event()
        self._latency = LatencyStats(window=cfg.latency_window)
        self._slot: LatestSlot[Pair] = LatestSlot()
        self._inbox: queue.Queue[tuple[str, zenoh.Query]] = queue.Queue()
        # Held around every poses put and the alive token's undeclaration, so no pose can
        # follow the token (the processing thread may be between its stop check and its put).
        self._outlet_lock = threading.Lock()
        self._outlets_closed = False
        self._tracker = RingTracker()
        # The exposure the next acquisition asks for, and the last one a processed frame had
        # (both multiples of the mode's): the processing thread decides, the acquiring one asks.
        self._exposure_next = 1.0
        self._exposure_last = 1.0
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
            outlets = self._declare(session, stack)
            pool = stack.enter_context(
                ThreadPoolExecutor(self.cfg.workers, thread_name_prefix="pipeline")
            )
            rings = stack.enter_context(
                _RingPool(
                    self.cfg.processes,
                    self.cfg.backoff_initial_s,
                    self.cfg.backoff_max_s,
                    self._stop,
                )
            )
            if rings.start_error is not None:
                self._health.error("ring workers did not start", rings.start_error)
                log.error("the rings run on the threads: %d workers did not start", rings.processes)
            log.info(
                "ringlocd %s: camera %s (%s) on %s, mode %s, listening on %s",
                __version__,
                self.cfg.camera_id,
                self.cfg.source,
                key(self.cfg.camera_id, "*"),
                self.mode,
                ", ".join(self.cfg.zenoh.listen) or "-",
            )
            threads = [
                threading.Thread(target=self._acquire_loop, args=(camera,), name="acquire"),
                threading.Thread(
                    target=self._process_loop, args=(outlets, pool, rings), name="process"
                ),
                threading.Thread(target=self._query_loop, name="queries"),
                threading.Thread(target=self._stats_loop, name="stats"),
                threading.Thread(target=self._watchdog_loop, name="watchdog"),
            ]
            for t in threads:
                t.daemon = True  # a thread stuck in a driver must not keep the process alive
                t.start()
            # READY once Zenoh is up and the camera has opened or been declared offline. In
            # steps, as below: a SIGTERM during start-up must not wait out the 60 s.
            ready_by = time.monotonic() + 60.0
            while not self._first_open.wait(0.5) and not self._stop.is_set():
                if time.monotonic() > ready_by:
                    break
            if not self._stop.is_set():
                self._notify.ready(self._health.status_line())
            # With a timeout: Python runs a signal handler only in the main thread, and a signal
            # the kernel hands to another thread does not wake a wait without one.
            while not self._stop.wait(0.5):
                pass
            if install_signals:  # we own the process: a hung teardown must still end it
                faulthandler.dump_traceback_later(STOP_DEADLINE_S, exit=True)
            # The token goes first: subscribers (the OpenIGTLink bridge) learn at once that no
            # more poses come, not after the loops have joined.
            with self._outlet_lock:
                self._outlets_closed = True
                outlets.alive.undeclare()
            self._health.set_state("stopping", "signal")
            self._notify.stopping()
            log.info("stopping")
            stop_began = time.monotonic()
            self._join(threads, deadline=stop_began + JOIN_S)
        # A loop left behind inside a driver's native code (a render, a USB transfer) must not be
        # running when the interpreter finalises: that aborts the process (SIGABRT, exit -6;
        # seen with a sim render on a loaded machine). It gets what is left of the stop's budget,
        # a second short of faulthandler's, which ends one that is truly stuck.
        for t in threads:
            t.join(timeout=max(0.0, stop_began + STOP_DEADLINE_S - 1.0 - time.monotonic()))
        log.info("stopped")
        self._notify.close()
        if install_signals:
            faulthandler.cancel_dump_traceback_later()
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

    def _declare(self, session: zenoh.Session, stack: contextlib.ExitStack) -> Outlets:
        cid = self.cfg.camera_id
        poses = session.declare_publisher(key(cid, "poses"), encoding=JSON)
        stack.callback(poses.undeclare)
        preview = None
        if self.cfg.preview:
            preview = session.declare_publisher(
                key(cid, "preview"), encoding=zenoh.Encoding.IMAGE_JPEG
            )
            stack.callback(preview.undeclare)
        for leaf in LEAVES:
            # The callback only hands the query over (Zenoh's thread must not run our code).
            q = session.declare_queryable(key(cid, leaf), self._hand_over(leaf))
            stack.callback(q.undeclare)
        token = session.liveliness().declare_token(key(cid, "alive"))
        return Outlets(poses, preview, token)

    def _hand_over(self, leaf: str) -> Callable[[zenoh.Query], None]:
        """A queryable callback that puts each query into the inbox, tagged with ``leaf``."""

        def put(query: zenoh.Query) -> None:
            self._inbox.put((leaf, query))

        return put

    @property
    def mode(self) -> str:
        """The quality mode acquisitions are made in now."""
        with self._mode_lock:
            return self._mode

    def _beat(self, loop: str) -> None:
        self._health.beat(loop)

    def _wait(self, seconds: float) -> None:
        """A wall-clock wait in the acquisition loop that still counts as the loop being alive."""
        end = time.monotonic() + seconds
        while not self._stop.is_set() and time.monotonic() < end:
            self._beat("acquire")
            self._stop.wait(min(0.5, end - time.monotonic()))

    # --- acquisition (the one thread that touches the camera) -----------------------------------
    def _report_camera(self, camera: Camera, ended: bool = False) -> None:
        intrinsics = None
        if camera.online:
            with contextlib.suppress(CameraError):
                intrinsics = asdict(camera.intrinsics)
        self._health.camera(CameraView(camera.online, intrinsics, ended))

    def _reopen(self, camera: Camera, backoff: float) -> float:
        """Try to open the camera; on failure wait out ``backoff`` and return the next one."""
        try:
            camera.open()
            self._report_camera(camera)
            self._first_open.set()
            return self.cfg.backoff_initial_s
        except (CameraUnavailable, BadRecording, ConfigError) as exc:
            self._health.error("camera unavailable", exc)
            self._health.set_state("camera_offline", str(exc))
            self._first_open.set()
            self._wait(backoff)  # a wall-clock wait, not a loop counter
            return min(backoff * 2, self.cfg.backoff_max_s)

    def _acquire_loop(self, camera: Camera) -> None:
        backoff = self.cfg.backoff_initial_s
        ended = False  # a take ran out: stay offline, do not replay it again
        while not self._stop.is_set():
            self._beat("acquire")
            if ended:
                self._first_open.set()
                self._wait(0.5)
                continue
            if not camera.online:
                self._report_camera(camera)
                backoff = self._reopen(camera, backoff)
                continue
            asked = 1.0
            try:
                if self.cfg.auto_exposure:
                    asked = camera.set_exposure(self._exposure_next)
                gray, depth = camera.acquire(self.mode)
            except EndOfStream as exc:
                ended = True
                self._report_camera(camera, ended=True)
                self._health.set_state("camera_offline", str(exc))
                continue
            except CaptureTimeout as exc:
                self._health.error("capture timeout", exc)
                self._health.settle()
                continue
            except (BadFrame, BadRecording) as exc:
                # never processed: no pose from a corrupt frame
                self._health.error("bad frame", exc)
                self._health.settle()
                continue
            except CameraError as exc:
                self._health.error("camera lost", exc)
                camera.close()
                self._report_camera(camera)
                self._health.set_state("camera_offline", str(exc))
                continue
            self._beat("acquire")
            if self._stop.is_set():
                break  # the frame in flight is dropped: we are stopping
            self._health.count(captured=1)
            if self._slot.put(Pair(gray, depth, time.time_ns(), camera.intrinsics, asked)):
                self._health.count(dropped=1)
            if not camera.realtime:
                self._slot.wait_empty(1.0)  # as fast as processing, without dropping

    # --- processing ------------------------------------------------------------------------------
    def _process_loop(self, outlets: Outlets, pool: ThreadPoolExecutor, rings: _RingPool) -> None:
        config = self._pipeline
        last_preview = 0.0
        while not self._stop.is_set():
            self._beat("process")
            pair = self._slot.take(timeout=0.2)
            if pair is None:
                continue
            try:
                result = locate_pair(
                    pair.gray,
                    pair.depth,
                    pair.intrinsics,
                    config,
                    executor=pool,
                    ring_executor=rings.executor,
                )
                # Decided here, inside the guard: the next acquisition's exposure, from this
                # frame's rings (the acquiring thread reads it; a float assignment is atomic).
                if self.cfg.auto_exposure:
                    self._exposure_next = next_exposure(pair.gray, result, pair.exposure)
            except (BadFrame, CameraError) as exc:
                self._health.error("bad frame", exc)
                self._health.settle()
                continue
            except BrokenProcessPool as exc:
                # A ring's worker died: that frame is lost, the daemon is not (_RingPool.died).
                # A stop signal to the whole service ends the workers too: then the daemon is
                # stopping, not hurt.
                if self._stop.wait(0.5):
                    continue
                self._health.error("ring worker died", exc)
                what = rings.died()
                log.error("a ring worker died on frame %s (%s); %s", pair.gray.seq, exc, what)
                self._beat("process")
                self._health.settle()
                continue
            except Exception as exc:  # a pipeline bug must not stop the daemon
                log.exception("pipeline failed on frame %s", pair.gray.seq)
                self._health.error("pipeline failure", exc)
                self._health.settle()
                continue
            rings.located()
            self._publish(outlets.poses, pair, result)
            self._exposure_last = pair.gray.exposure
            if (
                outlets.preview is not None
                and time.monotonic() - last_preview >= 1.0 / self.cfg.preview_hz
            ):
                last_preview = time.monotonic()
                outlets.preview.put(preview_jpeg(pair.gray.image, result))
            self._health.settle()

    def _publish(self, publisher: zenoh.Publisher, pair: Pair, result: FrameResult) -> None:
        ids = self._tracker.update(result.markers)
        published_ns = time.time_ns()
        latency = dict(result.latency_ms)
        latency["end_to_end"] = round((published_ns - pair.ready_ns) / 1e6, 3)
        msg = poses_message(
            camera_id=self.cfg.camera_id,
            seq=pair.depth.seq,
            # The frame's own mode: a replayed take delivers what was recorded, whatever was asked.
            mode=pair.gray.mode,
            gray_ns=pair.gray.stamp_ns,
            depth_ns=pair.depth.stamp_ns,
            ready_ns=pair.ready_ns,
            published_ns=published_ns,
            result=result,
            ids=ids,
            latency_ms=latency,
        )
        with self._outlet_lock:
            if self._outlets_closed:
                return  # the alive token is gone: no pose may follow it
            publisher.put(json.dumps(msg).encode())
        self._latency.add(latency)
        self._health.count(processed=1, rejected=len(result.rejected))

    # --- queries ---------------------------------------------------------------------------------
    def _query_loop(self) -> None:
        handlers = {"health": self._on_health, "latency": self._on_latency, "mode": self._on_mode}
        while not self._stop.is_set():
            try:
                leaf, query = self._inbox.get(timeout=0.2)  # the timeout only checks for a stop
            except queue.Empty:
                continue
            self._answer(handlers[leaf], leaf, query)
        # Stopping: what is still in the inbox is told so, not left to time out.
        while True:
            try:
                leaf, query = self._inbox.get_nowait()
            except queue.Empty:
                return
            self._answer(self._stopping, leaf, query)

    def _answer(
        self, handler: Callable[[zenoh.Query], None], leaf: str, query: zenoh.Query
    ) -> None:
        """Run ``handler`` on ``query``; a refusal or a failure is the query's error reply, and
        nothing it raises reaches the loop."""
        try:
            try:
                handler(query)
            except QueryRefused as why:
                self._refuse(query, str(why))
            except Exception as exc:  # one bad query must not stop the loop
                log.exception("query on %s failed", leaf)
                self._refuse(query, f"internal error: {exc}")
        except zenoh.ZError as exc:  # the querier went away: its reply has nowhere to go
            log.debug("reply on %s failed: %s", leaf, exc)
        finally:
            query.drop()

    def _stopping(self, query: zenoh.Query) -> None:
        raise QueryRefused(f"{self.cfg.camera_id} is stopping")

    def _reply(self, query: zenoh.Query, leaf: str, doc: dict[str, Any]) -> None:
        # On our own key: a query on ringloc/*/health must learn which camera answered.
        query.reply(key(self.cfg.camera_id, leaf), json.dumps(doc).encode(), encoding=JSON)

    @staticmethod
    def _refuse(query: zenoh.Query, message: str) -> None:
        query.reply_err(json.dumps({"error": message}).encode(), encoding=JSON)

    def health(self) -> dict[str, Any]:
        """The ``health`` document."""
        mode = self.mode
        snap = self._health.snapshot(get_mode(mode).cycle_s)
        view: CameraView = snap.pop("camera")
        camera: dict[str, Any] = {
            "id": self.cfg.camera_id,
            "source": self.cfg.source,
            "online": view.online,
        }
        if view.online and view.intrinsics is not None:
            camera["intrinsics"] = view.intrinsics
        return {
            "schema": HEALTH_SCHEMA,
            "state": snap.pop("state"),
            "reason": snap.pop("reason"),
            "camera": camera,
            **snap,
            "mode": mode,
            "exposure": {
                "auto": self.cfg.auto_exposure,
                "last": round(self._exposure_last, 4),
                "next": round(self._exposure_next, 4),
            },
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
        with self._mode_lock:
            if wanted is not None and wanted != self._mode:
                log.info("mode %s -> %s (by query)", self._mode, wanted)
                self._mode = wanted
            mode = self._mode
        self._reply(
            query,
            "mode",
            {
                "schema": MODE_SCHEMA,
                "camera_id": self.cfg.camera_id,
                "mode": mode,
                "modes": list(MODES),
            },
        )

    # --- watchdog ------------------------------------------------------------------------------
    def _watchdog_loop(self) -> None:
        """WATCHDOG=1 at half the systemd interval, only while both loops make progress."""
        period = self._notify.watchdog_s
        if period is None:
            return
        withheld = False
        while not self._stop.wait(period / 2):
            if self._health.oldest_beat_s() < period:
                self._notify.watchdog()
                withheld = False
            elif not withheld:
                withheld = True
                stalled = self._health.stalled(get_mode(self.mode).cycle_s)
                log.error("watchdog withheld: %s", stalled or "a loop is late")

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
