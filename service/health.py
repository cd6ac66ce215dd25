"""The daemon's health, Zenoh-free: its state and reason, what it has counted and seen go wrong,
the loops' heartbeats and stall detection, and the rate-limited fault log.

Every method is thread-safe (one lock); the acquisition, processing, query and watchdog threads
all report here, and the ``health`` reply is built from one ``snapshot()``. systemd hears each
state change through the notifier (``STATUS=``).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

from ringlocd.service.notify import Notifier
from ringlocd.service.stats import Counters

log = logging.getLogger(__name__)

DEGRADED_FOR_S = 10.0  # a frame error keeps health "degraded" this long
LOG_EVERY_S = 5.0  # at most one log line per fault kind in this long
STALL_MIN_S = 5.0  # a loop silent this long (or 3 cycles) is reported as stalled
LOOPS = ("acquire", "process")


@dataclass(frozen=True)
class CameraView:
    """What the acquisition thread last said about its camera (nobody else touches it)."""

    online: bool = False
    intrinsics: dict[str, Any] | None = None
    ended: bool = False  # a take ran out: offline for good


class Health:
    """State, reason, counters, faults, heartbeats; see the module docstring."""

    def __init__(
        self, notify: Notifier | None = None, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self._notify = notify or Notifier(env={})
        self._clock = clock
        self._lock = threading.Lock()
        self._state, self._reason = "starting", ""
        self._started = clock()
        self._counters = Counters()
        self._faults: dict[str, int] = {}
        self._logged: dict[str, tuple[float, int]] = {}  # kind -> (last logged, hidden since)
        self._last_error: dict[str, Any] | None = None
        self._last_error_at = -1e9
        self._beats = dict.fromkeys(LOOPS, clock())
        self._camera = CameraView()

    # --- state -----------------------------------------------------------------------------------
    @property
    def state(self) -> str:
        with self._lock:
            return self._state

    def set_state(self, state: str, reason: str = "") -> None:
        """Enter ``state``; a state change is logged and told to systemd, a new reason in the same
        state only updates health (or a faulty camera would flood the journal). Nothing leaves
        ``stopping``."""
        with self._lock:
            changed = self._enter(state, reason)
        self._told(changed)

    def _enter(self, state: str, reason: str) -> bool:
        """Under ``_lock``: the new state and reason; whether the state changed."""
        if self._state == "stopping":
            return False
        changed = state != self._state
        self._state, self._reason = state, reason
        return changed

    def _told(self, changed: bool) -> None:
        if changed:
            line = self.status_line()
            log.info("state %s", line)
            self._notify.status(line)

    def status_line(self) -> str:
        """``state: reason``, as systemd's STATUS= shows it."""
        with self._lock:
            return f"{self._state}{': ' + self._reason if self._reason else ''}"[:200]

    def settle(self) -> None:
        """After a frame: ``degraded`` while an error is recent, else ``ok``. The acquisition side
        owns ``camera_offline``: a frame still in processing when the camera went away or the take
        ended must not report the camera as working again."""
        with self._lock:  # one hold: the camera cannot go offline between the check and the set
            cam = self._camera
            if cam.ended or not cam.online:
                return
            recent = self._clock() - self._last_error_at < DEGRADED_FOR_S
            message = self._last_error["message"] if recent and self._last_error else ""
            changed = self._enter("degraded" if recent else "ok", message)
        self._told(changed)

    # --- the camera, as the acquisition thread reports it ---------------------------------------
    def camera(self, view: CameraView) -> None:
        """The acquisition thread's report on its camera (after an open, a loss, a close)."""
        with self._lock:
            self._camera = view

    @property
    def camera_view(self) -> CameraView:
        with self._lock:
            return self._camera

    # --- counts and faults -----------------------------------------------------------------------
    def count(self, **increments: int) -> None:
        """Add to the frame counters (captured, processed, dropped, rejected)."""
        with self._lock:
            for name, n in increments.items():
                setattr(self._counters, name, getattr(self._counters, name) + n)

    def error(self, what: str, exc: BaseException) -> None:
        """Count a fault of kind ``what``; log it at most once per kind every LOG_EVERY_S, with
        how many were hidden since (health keeps the full counts)."""
        now = self._clock()
        with self._lock:
            self._faults[what] = self._faults.get(what, 0) + 1
            self._last_error = {"message": f"{what}: {exc}", "time_ns": time.time_ns()}
            self._last_error_at = now
            last, hidden = self._logged.get(what, (-1e9, 0))
            if now - last < LOG_EVERY_S:
                self._logged[what] = (last, hidden + 1)
                return
            self._logged[what] = (now, 0)
        log.warning("%s: %s%s", what, exc, f" (+{hidden} more since)" if hidden else "")

    # --- heartbeats ------------------------------------------------------------------------------
    def beat(self, loop: str) -> None:
        """``loop`` made progress now."""
        self._beats[loop] = self._clock()  # one writer per key: no lock needed

    def oldest_beat_s(self) -> float:
        """Seconds since the loop that has gone longest without progress last beat."""
        return self._clock() - min(self._beats.values())

    def stalled(self, cycle_s: float) -> str | None:
        """Which loop has not made progress for longer than it may (acquisition: 3 cycles, at
        least STALL_MIN_S), if any."""
        limits = {"acquire": max(3 * cycle_s, STALL_MIN_S), "process": STALL_MIN_S}
        now = self._clock()
        for loop, limit in limits.items():
            if now - self._beats[loop] > limit:
                return f"{loop} loop stalled for {now - self._beats[loop]:.1f} s"
        return None

    # --- the health reply ------------------------------------------------------------------------
    def snapshot(self, cycle_s: float) -> dict[str, Any]:
        """State (``degraded`` with the reason while a loop is stalled), reason, camera view,
        uptime, frame counters and faults, taken at one instant."""
        stalled = self.stalled(cycle_s)
        with self._lock:
            state, reason = self._state, self._reason
            if stalled and state in ("ok", "degraded"):
                state, reason = "degraded", stalled
            return {
                "state": state,
                "reason": reason,
                "camera": self._camera,
                "uptime_s": round(self._clock() - self._started, 3),
                # errors is the sum over kinds, not a counter of its own
                "frames": asdict(self._counters) | {"errors": sum(self._faults.values())},
                "faults": dict(self._faults),
                "last_error": self._last_error,
            }
