"""Fault injection for the sim and replay sources (tests, soak benches): one plan, one place.

``?disconnect_after=N&disconnect_for_s=S``: after N captures the camera drops off the bus and
cannot be opened for S seconds (on the camera's clock). ``?corrupt_every=N``: every Nth
acquisition is corrupt, in turn all-zero depth, a wrong size, a saturated gray image; the camera
contract's checks turn each into BadFrame. ``?stall_after=N``: the capture after N hangs until the
camera is closed (on a virtual clock it raises CaptureTimeout at once instead).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from ringlocd.clock import Clock, VirtualClock
from ringlocd.errors import CameraUnavailable, CaptureTimeout
from ringlocd.frames import DepthFrame, GrayFrame

CORRUPTIONS = ("zero_depth", "wrong_size", "saturated_gray")


@dataclass(frozen=True)
class FaultParams:
    """URL parameters shared by the sources that can inject faults (0 = never)."""

    disconnect_after: int = field(default=0, metadata={"range": (0, 10**9)})
    disconnect_for_s: float = field(default=2.0, metadata={"range": (0.0, 3600.0)})
    corrupt_every: int = field(default=0, metadata={"range": (0, 10**9)})
    stall_after: int = field(default=0, metadata={"range": (0, 10**9)})


class FaultInjector:
    """Applies a FaultParams plan to one camera's captures."""

    def __init__(
        self,
        plan: FaultParams,
        clock: Clock,
        url: str,
        lost: Callable[[str], CameraUnavailable],
        online: Callable[[], bool],
    ) -> None:
        self.plan = plan
        self._clock = clock
        self._url = url
        self._lost = lost
        self._online = online
        self._captures = 0
        self._acquisitions = 0
        self._corrupt: str | None = None
        self._offline_until = -1e18

    def on_open(self) -> None:
        """Refuse to open inside a disconnect window; otherwise start counting afresh."""
        wait = self._offline_until - self._clock.monotonic()
        if wait > 0:
            raise CameraUnavailable(f"{self._url}: disconnected (simulated), back in {wait:.1f} s")
        self._captures = 0

    def on_capture(self, starts_acquisition: bool) -> None:
        """Count a capture; stall or disconnect as planned; pick this acquisition's corruption."""
        p = self.plan
        self._captures += 1
        if p.stall_after and self._captures > p.stall_after:
            while self._online() and not isinstance(self._clock, VirtualClock):
                self._clock.sleep(0.5)  # hangs until close(): the daemon's watchdog notices
            raise CaptureTimeout(f"{self._url}: capture stalled (simulated)")
        if p.disconnect_after and self._captures > p.disconnect_after:
            self._offline_until = self._clock.monotonic() + p.disconnect_for_s
            raise self._lost("USB disconnect (simulated)")
        if starts_acquisition:
            self._acquisitions += 1
            self._corrupt = None
            if p.corrupt_every and self._acquisitions % p.corrupt_every == 0:
                self._corrupt = CORRUPTIONS[(self._acquisitions // p.corrupt_every - 1) % 3]

    def gray(self, frame: GrayFrame) -> GrayFrame:
        """The gray frame as the plan spoils it."""
        if self._corrupt == "wrong_size":
            return replace(frame, image=frame.image[:-8])
        if self._corrupt == "saturated_gray":
            return replace(frame, image=np.full_like(frame.image, 255))
        return frame

    def depth(self, frame: DepthFrame) -> DepthFrame:
        """The depth frame as the plan spoils it."""
        if self._corrupt == "zero_depth":
            return replace(frame, depth=np.zeros_like(frame.depth))
        return frame
