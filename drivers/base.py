"""The camera contract. Every backend (sim, replay, oak, the test fakes) implements this class.

Contract
--------
Construction never touches hardware and never fails because a camera is absent; only ``open()``
does, with :class:`~ringlocd.errors.CameraUnavailable`.

``open()`` / ``close()``
    Both idempotent: calling either twice is harmless. ``close()`` never raises. A camera is a
    context manager: ``with open_camera(url) as cam:`` opens and closes it.
``online``
    True between a successful ``open()`` and ``close()`` (or a fault that took the device away).
``intrinsics``
    :class:`~ringlocd.frames.Intrinsics` of the gray grid: fx, fy, cx, cy, width, height and the
    depth scale (depth units per metre). Valid once open; raises CameraUnavailable before.
``capture_gray(mode)`` then ``capture_depth(mode)``
    The two-step acquisition: a clean gray image (flood light on, projector off), then depth
    (projector on). ``acquire(mode)`` adds a second gray image after the depth step, as
    ``DepthFrame.after``: the two gray images bracket the depth step, so motion during it shows.
    ``capture_oneshot(mode)`` is the simultaneous acquisition: one exposure with the projector
    on, so the gray image shows the speckle dots. ``mode`` is a quality-mode name from
    :mod:`ringlocd.modes` (or its row); an unknown name raises ConfigError.
Frames
    Gray is uint8 HxW, depth uint16 HxW with 0 = invalid, registered to the gray grid: same size,
    same pixel mapping, so pixel (u, v) of both images sees the same ray. Each frame carries its
    own CLOCK_REALTIME stamp in ns, the device time where the device has one, and a sequence
    number that never goes backwards. Live cameras count every capture; replay re-emits the
    take's frame index, which the gray and depth of one pair share.
``set_exposure(scale)``
    From the next capture on, expose at ``scale`` times the mode's exposure (light collected x
    gain), within EXPOSURE_RANGE; returns the scale asked for after that clamp. Each backend
    does what its sensor allows (the OAK-D Pro brightens only by gain, up to ISO 1600), and each
    gray frame says what it had (``GrayFrame.exposure``), so a controller reads the truth from
    the frames. A take cannot change its exposure and reports what it recorded. Both steps of an
    acquisition use it: the projector's dots brighten with the flood's ring.
``facts()`` and ``measure_switch(mode)``
    What only a device can say about itself, for ``ringlocd check``: USB speed, calibration,
    chip temperature, clock offset, frames discarded at light switches, and the measured number
    of frames until the gray level settles after a switch. None where a source has no such
    thing (the simulator has no USB; a take has no emitters).
Errors
    CameraUnavailable (not open, unplugged), CaptureTimeout (deadline passed), BadFrame (the
    backend produced something that breaks this contract), EndOfStream (a take ran out),
    BadRecording (a malformed take). A driver never returns garbage silently: every frame is
    checked here, in the base class, before it reaches the caller.
"""

from __future__ import annotations

import abc
import logging
import math
from dataclasses import dataclass, replace
from types import TracebackType

import numpy as np

from ringlocd.clock import Clock, SystemClock
from ringlocd.errors import BadFrame, CameraUnavailable, ConfigError
from ringlocd.frames import DepthFrame, GrayFrame, Intrinsics
from ringlocd.modes import QualityMode, get_mode

log = logging.getLogger(__name__)

# What set_exposure accepts, as multiples of a mode's exposure: from a ring at 300 mm under a hot
# spot (about x2 too bright) to one at 700 mm at a vignetted corner (about x3 too dim), with a
# step of headroom each way.
EXPOSURE_RANGE = (0.125, 4.0)


@dataclass(frozen=True)
class DeviceFacts:
    """What a device says about itself; None where a source has no such thing."""

    usb_speed: str | None = None  # "super", "high" (USB2), ...
    calibration: str | None = None  # "present (...)" or "absent"
    chip_temperature_c: float | None = None
    clock_offset_ms: float | None = None  # host-synced minus device clock, at the last frame
    discarded_frames: int | None = None  # frames in flight at a light switch, dropped so far


class Camera(abc.ABC):
    """Abstract camera. Subclasses implement the ``_``-prefixed hooks; callers use the rest."""

    #: The URL scheme this backend serves (``sim``, ``replay``, ``oak``).
    scheme: str = ""

    def __init__(self, url: str) -> None:
        self.url = url
        self._online = False
        self._last_seq: int | None = None
        self._exposure = 1.0

    # --- lifecycle -----------------------------------------------------------------------------
    def open(self) -> None:
        """Open the device. Idempotent. Raises CameraUnavailable when it cannot be opened."""
        if self._online:
            return
        self._open()
        self._online = True
        log.info("camera %s opened", self.url)

    def close(self) -> None:
        """Release the device. Idempotent and never raises."""
        if not self._online:
            return
        self._online = False
        try:
            self._close()
        except Exception:  # close() must never raise; the fault is logged instead
            log.exception("camera %s: error while closing", self.url)
        log.info("camera %s closed", self.url)

    @property
    def online(self) -> bool:
        """True while the camera is open and delivering frames."""
        return self._online

    @property
    def realtime(self) -> bool:
        """True if a capture takes the mode's real time (a device, the sim on the wall clock,
        a take at its recorded pace); False for sources that deliver as fast as they are asked.
        """
        return True

    @property
    def clock(self) -> Clock:
        """The clock the source waits on: the wall clock, unless it keeps its own (a virtual one
        in tests and benches)."""
        return SystemClock()

    def __enter__(self) -> Camera:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # --- facts -----------------------------------------------------------------------------------
    @property
    def intrinsics(self) -> Intrinsics:
        """Intrinsics of the gray grid (and so of the registered depth)."""
        self._require_online()
        return self._intrinsics()

    def facts(self) -> DeviceFacts:
        """What the device says about itself (all None for sources that are not devices)."""
        return DeviceFacts()

    def measure_switch(self, mode: str | QualityMode) -> int | None:
        """Frames, from the first exposed after a switch to the gray step's light, until the gray
        level settles; None for sources without emitters."""
        get_mode(mode)
        return None

    # --- acquisition -----------------------------------------------------------------------------
    def set_exposure(self, scale: float) -> float:
        """Expose the following captures at ``scale`` x the mode's exposure (clamped to
        EXPOSURE_RANGE); returns the clamped scale. ConfigError unless ``scale`` is a positive
        finite number."""
        if not isinstance(scale, int | float) or not math.isfinite(scale) or scale <= 0:
            raise ConfigError(
                f"{self.url}: exposure scale must be a positive number, got {scale!r}"
            )
        self._exposure = float(min(max(scale, EXPOSURE_RANGE[0]), EXPOSURE_RANGE[1]))
        return self._exposure

    def capture_gray(self, mode: str | QualityMode) -> GrayFrame:
        """Step one of the two-step acquisition: a gray image with the projector off."""
        row = get_mode(mode)
        self._require_online()
        return self._check_gray(self._capture_gray(row))

    def capture_depth(self, mode: str | QualityMode) -> DepthFrame:
        """Step two: a depth map with the projector on, registered to the gray grid."""
        row = get_mode(mode)
        self._require_online()
        return self._check_depth(self._capture_depth(row))

    def capture_oneshot(self, mode: str | QualityMode) -> tuple[GrayFrame, DepthFrame]:
        """Gray and depth from one exposure with the projector on (speckle on the gray)."""
        row = get_mode(mode)
        self._require_online()
        gray, depth = self._capture_oneshot(row)
        return self._check_gray(gray), self._check_depth(depth)

    def acquire(self, mode: str | QualityMode) -> tuple[GrayFrame, DepthFrame]:
        """One acquisition in ``mode``: gray, depth, then a second gray image that brackets the
        depth step (``DepthFrame.after``); or gray and depth at once for a oneshot mode."""
        row = get_mode(mode)
        if row.oneshot:
            return self.capture_oneshot(row)
        gray = self.capture_gray(row)
        depth = self.capture_depth(row)
        after = self._capture_after(row)
        if after is None:
            return gray, depth
        return gray, replace(depth, after=self._check_gray(after))

    # --- hooks for backends -----------------------------------------------------------------
    @abc.abstractmethod
    def _open(self) -> None: ...

    @abc.abstractmethod
    def _close(self) -> None: ...

    @abc.abstractmethod
    def _intrinsics(self) -> Intrinsics: ...

    @abc.abstractmethod
    def _capture_gray(self, mode: QualityMode) -> GrayFrame: ...

    @abc.abstractmethod
    def _capture_depth(self, mode: QualityMode) -> DepthFrame: ...

    @abc.abstractmethod
    def _capture_oneshot(self, mode: QualityMode) -> tuple[GrayFrame, DepthFrame]: ...

    def _capture_after(self, mode: QualityMode) -> GrayFrame | None:
        """The gray image after a depth step: a live source takes another gray step."""
        return self._capture_gray(mode)

    def _lost(self, reason: str) -> CameraUnavailable:
        """Mark the camera gone (a fault, not a close()) and return the error to raise."""
        self._online = False
        try:
            self._close()
        except Exception:  # the device is already gone; releasing it must not raise again
            log.exception("camera %s: error while releasing a lost device", self.url)
        log.warning("camera %s lost: %s", self.url, reason)
        return CameraUnavailable(f"camera {self.url} lost: {reason}")

    # --- the checks that keep garbage out ---------------------------------------------------
    def _require_online(self) -> None:
        if not self._online:
            raise CameraUnavailable(f"camera {self.url} is not open")

    def _check_image(self, what: str, image: object, dtype: type, seq: int) -> None:
        shape = self._intrinsics().shape
        if not isinstance(image, np.ndarray):
            raise BadFrame(
                f"{self.url}: {what} frame {seq} is {type(image).__name__}, not an array"
            )
        if image.dtype != dtype or image.shape != shape:
            raise BadFrame(
                f"{self.url}: {what} frame {seq} is {image.dtype} {image.shape}, "
                f"expected {np.dtype(dtype)} {shape}"
            )

    def _check_seq(self, what: str, seq: int) -> None:
        # Gray and depth of one two-step pair may share a seq (replay re-emits the take's index),
        # so the sequence may repeat but must never go backwards.
        if self._last_seq is not None and seq < self._last_seq:
            raise BadFrame(f"{self.url}: {what} seq {seq} went backwards from {self._last_seq}")
        self._last_seq = seq

    def _check_gray(self, frame: GrayFrame) -> GrayFrame:
        self._check_image("gray", frame.image, np.uint8, frame.seq)
        lo, hi = int(frame.image.min()), int(frame.image.max())
        if lo == hi:  # saturated, black or stuck: no scene has one grey level everywhere
            raise BadFrame(f"{self.url}: gray frame {frame.seq} is flat (every pixel {lo})")
        self._check_seq("gray", frame.seq)
        return frame

    def _check_depth(self, frame: DepthFrame) -> DepthFrame:
        self._check_image("depth", frame.depth, np.uint16, frame.seq)
        if not frame.depth.any():
            raise BadFrame(f"{self.url}: depth frame {frame.seq} has no valid pixel")
        self._check_seq("depth", frame.seq)
        return frame
