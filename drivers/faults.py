"""Fault injection as a camera that wraps another, as pyserial's ``spy://`` wraps a port.

The fault parameters work on any source URL, ``oak://`` included, so a soak on real hardware can
inject them; the sources themselves know nothing about faults.

``?disconnect_after=N&disconnect_for_s=S``: after N captures the camera drops off the bus and
cannot be opened for S seconds (on the camera's clock). ``?corrupt_every=N``: every Nth
acquisition is corrupt, in turn all-zero depth, a wrong size, a saturated gray image; the camera
contract's checks turn each into BadFrame. ``?stall_after=N``: the capture after N hangs until the
camera is closed (on a virtual clock it raises CaptureTimeout at once instead).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import numpy as np

from ringlocd.clock import Clock, VirtualClock
from ringlocd.drivers.base import Camera, DeviceFacts
from ringlocd.errors import CameraUnavailable, CaptureTimeout
from ringlocd.frames import DepthFrame, GrayFrame, Intrinsics
from ringlocd.modes import QualityMode

CORRUPTIONS = ("zero_depth", "wrong_size", "saturated_gray")


@dataclass(frozen=True)
class FaultParams:
    """The fault-injection URL parameters, on any source (0 = never)."""

    disconnect_after: int = field(default=0, metadata={"range": (0, 10**9)})
    disconnect_for_s: float = field(default=2.0, metadata={"range": (0.0, 3600.0)})
    corrupt_every: int = field(default=0, metadata={"range": (0, 10**9)})
    stall_after: int = field(default=0, metadata={"range": (0, 10**9)})


FAULT_KEYS = frozenset(f.name for f in fields(FaultParams))


class FaultyCamera(Camera):
    """``inner`` with a FaultParams plan applied to its captures; the contract's checks (this
    class's base) then see the spoiled frames as a real driver's would."""

    def __init__(self, inner: Camera, plan: FaultParams, clock: Clock) -> None:
        super().__init__(inner.url)
        self.scheme = inner.scheme
        self.inner = inner
        self.plan = plan
        self._clock = clock
        self._captures = 0
        self._acquisitions = 0
        self._corrupt: str | None = None
        self._offline_until = -1e18

    # --- lifecycle: the inner camera's, with the disconnect window in front -------------------
    def open(self) -> None:
        """Open, unless inside a simulated disconnect window (CameraUnavailable then)."""
        if self._online and not self.inner.online:
            self._online = False  # the inner device went away by itself: reopen it
        super().open()

    @property
    def online(self) -> bool:
        return self._online and self.inner.online

    @property
    def realtime(self) -> bool:
        return self.inner.realtime

    @property
    def clock(self) -> Clock:
        return self._clock

    def facts(self) -> DeviceFacts:
        return self.inner.facts()

    def measure_switch(self, mode: str | QualityMode) -> int | None:
        return self.inner.measure_switch(mode)

    def set_exposure(self, scale: float) -> float:
        return self.inner.set_exposure(super().set_exposure(scale))

    def _open(self) -> None:
        wait = self._offline_until - self._clock.monotonic()
        if wait > 0:
            raise CameraUnavailable(f"{self.url}: disconnected (simulated), back in {wait:.1f} s")
        self.inner.open()
        self._captures = 0

    def _close(self) -> None:
        self.inner.close()

    def _intrinsics(self) -> Intrinsics:
        return self.inner.intrinsics

    # --- captures --------------------------------------------------------------------------------
    def _on_capture(self, starts_acquisition: bool) -> None:
        """Count a capture; stall or disconnect as planned; pick this acquisition's corruption."""
        p = self.plan
        self._captures += 1
        if p.stall_after and self._captures > p.stall_after:
            while self._online and not isinstance(self._clock, VirtualClock):
                self._clock.sleep(0.5)  # hangs until close(): the daemon's watchdog notices
            raise CaptureTimeout(f"{self.url}: capture stalled (simulated)")
        if p.disconnect_after and self._captures > p.disconnect_after:
            self._offline_until = self._clock.monotonic() + p.disconnect_for_s
            raise self._lost("USB disconnect (simulated)")
        if starts_acquisition:
            self._acquisitions += 1
            self._corrupt = None
            if p.corrupt_every and self._acquisitions % p.corrupt_every == 0:
                self._corrupt = CORRUPTIONS[(self._acquisitions // p.corrupt_every - 1) % 3]

    def _gray(self, frame: GrayFrame) -> GrayFrame:
        if self._corrupt == "wrong_size":
            return replace(frame, image=frame.image[:-8])
        if self._corrupt == "saturated_gray":
            return replace(frame, image=np.full_like(frame.image, 255))
        return frame

    def _depth(self, frame: DepthFrame) -> DepthFrame:
        if self._corrupt == "zero_depth":
            return replace(frame, depth=np.zeros_like(frame.depth))
        return frame

    def _capture_gray(self, mode: QualityMode) -> GrayFrame:
        self._on_capture(starts_acquisition=True)
        return self._gray(self.inner.capture_gray(mode))

    def _capture_depth(self, mode: QualityMode) -> DepthFrame:
        self._on_capture(starts_acquisition=False)
        return self._depth(self.inner.capture_depth(mode))

    def _capture_after(self, mode: QualityMode) -> GrayFrame | None:
        # The inner camera's own after-image (None where its depth frame carries one, as a
        # take's does); acquire() checks it.
        after = self.inner._capture_after(mode)
        if after is None:
            return None
        self._on_capture(starts_acquisition=False)
        return self._gray(after)

    def _capture_oneshot(self, mode: QualityMode) -> tuple[GrayFrame, DepthFrame]:
        self._on_capture(starts_acquisition=True)
        gray, depth = self.inner.capture_oneshot(mode)
        return self._gray(gray), self._depth(depth)
