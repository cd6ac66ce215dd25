"""``oak://[device-id]``: the Luxonis OAK-D Pro behind the camera contract.

Two-step acquisition with the IR emitters: the gray image is the rectified left mono with the
flood light on and the dot projector off; depth is StereoDepth aligned to rectified left, in mm,
with the projector on and the flood off. Frames already in flight when the illumination changes
were exposed under the old light, so after each switch the driver discards every frame whose
host-synced timestamp is earlier than SETTLE_FRAMES frame periods after the switch (chosen over
strobing per frame with a Script node: simpler, and the cost, two frame periods per switch, is in
the mode table's times). Depth of a mode that averages N frames is the per-pixel mean of N clean
frames, over the frames where the pixel is valid; a pixel valid in fewer than half stays 0. The
device sends depth in 1/8 mm (settings.DEPTH_UNITS_PER_M), and the mean keeps that unit.

The depth frame also carries the rectified IR pair its frames were matched from (the mean of the
same exposures' rectified left and right, DepthFrame.pair): the pipeline measures each ring's face
on it, where the device's own matcher has an unmeasured bias (pipeline/pair.py). The three
streams are matched by their device timestamps, never by arrival order (_shots says why).

Faults (DeviceLost from the backend) close the link and raise CameraUnavailable; the next open()
rediscovers the device and rebuilds the pipeline. Construction never touches the device.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import cv2
import numpy as np

from ringlocd.drivers.base import Camera, DeviceFacts
from ringlocd.drivers.oak import usb
from ringlocd.drivers.oak.backend import DeviceLost, DeviceRecord, OakBackend, OakLink, RawFrame
from ringlocd.drivers.oak.settings import (
    CONTROL_SETTLE_FRAMES,
    DEPTH_UNITS_PER_M,
    EXPOSURE_MATCH,
    SETTLE_FRAMES,
    exposure_for,
    exposure_scale,
    stream_settings,
)
from ringlocd.errors import BadFrame, CameraUnavailable, CaptureTimeout
from ringlocd.frames import DepthFrame, GrayFrame, Intrinsics
from ringlocd.modes import DEFAULT_MODE, QualityMode, get_mode

log = logging.getLogger(__name__)
T = TypeVar("T")

TIMEOUT_MARGIN_S = 1.0  # beyond a step's expected time before a capture counts as stalled
USB_RESET_EVERY_S = 60.0  # a stuck device gets at most one USB reset in this long
SWITCH_PROBE_FRAMES = 8  # gray frames watched after a light switch (ringlocd check)
SAME_EXPOSURE_PERIODS = 0.25  # frames stamped closer than this (in frame periods) are one exposure


def default_backend() -> OakBackend:
    """The real depthai backend (imports depthai, so only when an oak:// camera opens)."""
    from ringlocd.drivers.oak.depthai_backend import DepthaiBackend

    return DepthaiBackend()


class OakCamera(Camera):
    """The OAK-D Pro. ``device_id`` is a device id or a USB port path; empty picks the first."""

    scheme = "oak"

    def __init__(
        self,
        url: str,
        device_id: str = "",
        *,
        backend: OakBackend | Callable[[], OakBackend] | None = None,
        usb_backend: Any = None,
    ) -> None:
        super().__init__(url)
        self._usb_backend = usb_backend  # pyusb backend (None: libusb); tests pass a fake
        self.device_id = device_id
        self._backend_arg = backend
        self._backend: OakBackend | None = None
        self._link: OakLink | None = None
        self._intr: Intrinsics | None = None
        self._seq = 0
        self.device: DeviceRecord | None = None
        self.discarded = 0  # frames dropped because they carried the previous illumination
        self._clock_offset_s: float | None = None  # host-synced minus device time, last frame
        self._last_mode = get_mode(DEFAULT_MODE)
        self._last_reset = -1e9
        self._sent: tuple[int, int] | None = None  # (exposure us, ISO) last set on the link
        self._control_after = 0.0  # frames without exposure metadata count from this host time
        self._no_metadata_logged = False

    # --- lifecycle -------------------------------------------------------------------------------
    def _get_backend(self) -> OakBackend:
        if self._backend is None:
            b = self._backend_arg
            self._backend = b() if callable(b) else (b or default_backend())
        return self._backend

    def _unreachable(self) -> CameraUnavailable:
        """No device for depthai: if USB still sees one, it is stuck; reset it (recovery step)."""
        try:
            stuck = [c for c in usb.list_cameras(self._usb_backend) if c.accessible]
        except (ValueError, OSError) as exc:  # no libusb backend, or the bus cannot be read
            log.debug("USB listing failed: %s", exc)
            stuck = []
        if stuck:
            path = stuck[0].port_path
            if time.monotonic() - self._last_reset < USB_RESET_EVERY_S:
                return CameraUnavailable(
                    f"{self.url}: the device at USB {path} is on the bus "
                    "but does not answer (USB reset already issued)"
                )
            self._last_reset = time.monotonic()
            try:
                usb.reset(path, self._usb_backend)
            except OSError as exc:  # usb.core.USBError too: e.g. the device re-enumerating
                return CameraUnavailable(
                    f"{self.url}: the device at USB {path} is on the bus but does not answer, "
                    f"and its USB reset failed: {exc}"
                )
            return CameraUnavailable(
                f"{self.url}: the device at USB {path} is on the bus but "
                "does not answer; USB reset issued"
            )
        return CameraUnavailable(
            f"{self.url}: no OAK device found (check the USB cable, and "
            "`ringlocd devices` for permissions)"
        )

    def _pick(self, devices: list[DeviceRecord]) -> DeviceRecord:
        if not devices:
            raise self._unreachable()
        if not self.device_id:
            return devices[0]
        for d in devices:
            if (
                self.device_id in (d.device_id, d.name)
                or d.name.split(".", 1)[-1] == self.device_id.split(".", 1)[-1]
            ):  # the bus may change when it boots
                return d
        seen = ", ".join(f"{d.device_id or '?'} at {d.name}" for d in devices)
        raise CameraUnavailable(f"{self.url}: device {self.device_id} not found; present: {seen}")

    def _connect(self, mode: QualityMode) -> None:
        try:
            devices = self._get_backend().list_devices()
            device = self._pick(devices)
            link = self._get_backend().connect(device, stream_settings(mode))
        except (DeviceLost, RuntimeError) as exc:
            raise CameraUnavailable(f"{self.url}: cannot start the device: {exc}") from None
        self._link, self.device, self._last_mode = link, device, mode
        self._sent = (link.settings.exposure_us, link.settings.iso)  # the initial control
        k = link.intrinsics()
        s = link.settings
        self._intr = Intrinsics(
            s.width,
            s.height,
            k.fx,
            k.fy,
            k.cx,
            k.cy,
            DEPTH_UNITS_PER_M,
            source=k.source,
            baseline_mm=k.baseline_mm,
        )
        if link.usb_speed() not in ("super", "super_plus"):
            log.warning(
                "%s: running at USB %s speed; use a USB3 port and cable", self.url, link.usb_speed()
            )

    def _open(self) -> None:
        self._connect(self._last_mode)  # after a fault, rebuild for the mode in use

    def _close(self) -> None:
        link, self._link = self._link, None
        if link is not None:
            link.close()

    def _intrinsics(self) -> Intrinsics:
        assert self._intr is not None
        return self._intr

    # --- helpers ---------------------------------------------------------------------------------
    def _ready(self, mode: QualityMode) -> OakLink:
        """The link, rebuilt if ``mode`` needs other pipeline settings."""
        assert self._link is not None
        if self._link.settings != stream_settings(mode):
            log.info("%s: rebuilding the pipeline for %s", self.url, mode.name)
            self._close()
            try:
                self._connect(mode)
            except CameraUnavailable as exc:
                raise self._lost(str(exc)) from None
        assert self._link is not None
        return self._link

    def _clean_frames(
        self,
        read: Callable[[float], RawFrame | None],
        after_s: float,
        count: int,
        deadline_s: float,
        what: str,
        exposure: tuple[int, int] | None = None,
    ) -> list[RawFrame]:
        """``count`` frames exposed after ``after_s``, discarding older ones in flight, and,
        given ``exposure`` (us, ISO), those whose own metadata shows another: the sensors take a
        new exposure some frames after it is sent, and no timestamp says which."""
        frames: list[RawFrame] = []
        while len(frames) < count:
            left = deadline_s - time.monotonic()
            if left <= 0:
                raise CaptureTimeout(
                    f"{self.url}: no {what} frame within the deadline "
                    f"({len(frames)}/{count} received)"
                )
            frame = read(min(left, 0.5))
            if frame is None:
                continue
            if frame.host_s < after_s or not self._exposed_as(frame, exposure):
                self.discarded += 1
                continue
            frames.append(frame)
        return frames

    def _switch(self, link: OakLink, projector: float, flood: float) -> float:
        """Set the emitters; return the host time after which frames carry the new light."""
        link.set_illumination(projector, flood)
        return time.monotonic() + SETTLE_FRAMES / link.settings.fps

    def _set_exposure(self, link: OakLink, mode: QualityMode) -> tuple[int, int]:
        """Send the exposure the camera was asked for (set_exposure) where the link has
        another; return it as (us, ISO)."""
        want = exposure_for(mode, self._exposure)
        if want != self._sent:
            link.set_exposure(*want)
            self._sent = want
            self._control_after = time.monotonic() + CONTROL_SETTLE_FRAMES / link.settings.fps
        return want

    def _exposed_as(self, frame: RawFrame, exposure: tuple[int, int] | None) -> bool:
        """The frame had ``exposure`` (us, ISO): by its own metadata, within EXPOSURE_MATCH;
        without metadata, by being exposed CONTROL_SETTLE_FRAMES after the last change."""
        if exposure is None:
            return True
        had = _stated_exposure(frame)
        if had is None:
            if not self._no_metadata_logged:
                log.warning("%s: frames carry no exposure metadata; settling by time", self.url)
                self._no_metadata_logged = True
            return frame.host_s >= self._control_after
        return abs(had[0] * had[1] / (exposure[0] * exposure[1]) - 1.0) <= EXPOSURE_MATCH

    def _stamp(self, frame: RawFrame) -> tuple[int, int]:
        """CLOCK_REALTIME and device ns of the end of the frame's exposure (the contract's)."""
        self._clock_offset_s = frame.host_s - frame.device_s
        end_s = frame.host_s + frame.exposure_s
        return round(end_s * 1e9) + realtime_minus_monotonic_ns(), round(
            (frame.device_s + frame.exposure_s) * 1e9
        )

    def _next_seq(self) -> int:
        self._seq += 1  # our own count: the device's restarts when the pipeline is rebuilt
        return self._seq

    def _guard(self, step: Callable[[], T]) -> T:
        try:
            return step()
        except DeviceLost as exc:
            raise self._lost(str(exc)) from None

    # --- what the device says about itself (ringlocd check) ---------------------------------
    def facts(self) -> DeviceFacts:
        self._require_online()
        assert self._link is not None
        link = self._link
        return self._guard(
            lambda: DeviceFacts(
                usb_speed=link.usb_speed(),
                calibration=link.calibration(),
                chip_temperature_c=link.chip_temperature_c(),
                clock_offset_ms=None
                if self._clock_offset_s is None
                else round(self._clock_offset_s * 1e3, 3),
                discarded_frames=self.discarded,
            )
        )

    def measure_switch(self, mode: str | QualityMode) -> int | None:
        """Switch from the depth step's light to the gray step's and watch the raw gray level:
        the frames, from the first one exposed after the command, until it stays settled."""
        row = get_mode(mode)
        self._require_online()
        return settle_frames(self._guard(lambda: self._switch_levels(row)))

    def _switch_levels(self, mode: QualityMode) -> list[float]:
        link = self._ready(mode)
        link.set_illumination(mode.projector, 0.0)
        time.sleep(4 / link.settings.fps)  # well under the depth step's light
        link.set_illumination(0.0, mode.flood)
        commanded = time.monotonic()
        deadline = commanded + 2.0
        levels: list[float] = []
        while len(levels) < SWITCH_PROBE_FRAMES and time.monotonic() < deadline:
            frame = link.next_left(0.5)
            if frame is not None and frame.host_s >= commanded:
                h, w = frame.data.shape
                levels.append(float(frame.data[h // 4 : 3 * h // 4, w // 4 : 3 * w // 4].mean()))
        if len(levels) < SWITCH_PROBE_FRAMES:
            raise CaptureTimeout(f"{self.url}: too few gray frames to measure the light switch")
        return levels

    # --- captures --------------------------------------------------------------------------------
    def _gray(self, mode: QualityMode) -> GrayFrame:
        link = self._ready(mode)
        exposure = self._set_exposure(link, mode)
        after = self._switch(link, 0.0, mode.flood)
        deadline = time.monotonic() + mode.gray_s + TIMEOUT_MARGIN_S
        (frame,) = self._clean_frames(link.next_left, after, 1, deadline, "gray", exposure)
        return self._gray_frame(frame, mode, self._next_seq(), exposure)

    def _gray_frame(
        self, frame: RawFrame, mode: QualityMode, seq: int, exposure: tuple[int, int]
    ) -> GrayFrame:
        stamp, dev = self._stamp(frame)
        had = _stated_exposure(frame) or exposure
        return GrayFrame(
            np.ascontiguousarray(self._on_grid(frame.data, "rectified-left", frame.sequence)),
            seq,
            stamp,
            mode.name,
            dev,
            exposure=exposure_scale(mode, *had),
        )

    def _depth(self, mode: QualityMode) -> DepthFrame:
        link = self._ready(mode)
        exposure = self._set_exposure(link, mode)  # in force already after a pair's gray step
        after = self._switch(link, mode.projector, 0.0)
        deadline = time.monotonic() + mode.depth_s + TIMEOUT_MARGIN_S
        shots = self._shots(link, after, mode.depth_frames, deadline, exposure)
        depth = self._to_grid(average_depth([shot.depth.data for shot in shots]))
        stamp, dev = self._stamp(shots[-1].depth)
        return DepthFrame(depth, self._next_seq(), stamp, mode.name, dev, pair=self._pair(shots))

    def _oneshot(self, mode: QualityMode) -> tuple[GrayFrame, DepthFrame]:
        link = self._ready(mode)
        exposure = self._set_exposure(link, mode)
        after = self._switch(link, mode.projector, mode.flood)
        deadline = time.monotonic() + mode.acquisition_s + TIMEOUT_MARGIN_S
        # One exposure for both: its rectified left is the gray image, under both lights.
        (shot,) = self._shots(link, after, 1, deadline, exposure)
        seq = self._next_seq()
        gray = self._gray_frame(shot.left, mode, seq, exposure)
        depth = self._to_grid(shot.depth.data)
        pair = self._pair([shot])
        return gray, DepthFrame(depth, seq, gray.stamp_ns, mode.name, gray.device_ns, pair=pair)

    def _shots(
        self,
        link: OakLink,
        after_s: float,
        count: int,
        deadline_s: float,
        exposure: tuple[int, int],
    ) -> list[_Shot]:
        """``count`` exposures after ``after_s``, each as its depth and the rectified pair it
        was matched from: the three streams' frames of one exposure. Each queue drops its own
        oldest frames when the host falls behind, so an exposure one of them lost is skipped
        (and counted in ``discarded``) rather than paired with its neighbour's.

        Frames of one exposure are found by their device stamps, not their sequence
        numbers: the two mono cameras keep counters of their own, which depthai users have seen
        one apart on frames exposed microseconds apart (luxonis/depthai-ros#441)."""

        def clean(read: Callable[[float], RawFrame | None], what: str, **kw: Any) -> RawFrame:
            return self._clean_frames(read, after_s, 1, deadline_s, what, **kw)[0]

        # Exposures lie a frame period apart: anything within a quarter of one is the same.
        same_s = SAME_EXPOSURE_PERIODS / link.settings.fps
        # The exposure is checked on the left camera's own frames (the gray image's stream).
        left = _InOrder(lambda: clean(link.next_left, "rectified-left", exposure=exposure), same_s)
        right = _InOrder(lambda: clean(link.next_right, "rectified-right"), same_s)
        shots: list[_Shot] = []
        while len(shots) < count:
            depth = clean(link.next_depth, "depth")
            pair = left.at(depth.stamp_device_s), right.at(depth.stamp_device_s)
            if pair[0] is None or pair[1] is None:
                self.discarded += 1
                continue
            shots.append(_Shot(depth, pair[0], pair[1]))
        # The left and right frames of exposures whose depth frame the depth queue lost.
        self.discarded += left.passed + right.passed
        return shots

    def _pair(self, shots: list[_Shot]) -> tuple[np.ndarray, np.ndarray]:
        """The mean of the shots' rectified pair on the output grid (float32, DN):
        DepthFrame.pair, the images the pipeline measures each ring's face on."""
        last = shots[-1]
        left = self._on_grid(_mean([s.left for s in shots]), "rectified-left", last.left.sequence)
        right = self._on_grid(
            _mean([s.right for s in shots]), "rectified-right", last.right.sequence
        )
        return left, right

    def _on_grid(self, image: np.ndarray, what: str, sequence: int) -> np.ndarray:
        """A rectified image on the output grid. 400P modes match on 640x400; the contract's
        grid is 800P, so those are upsampled linearly (the depth is repeated 2x2: _to_grid)."""
        assert self._link is not None
        s = self._link.settings
        if image.shape == (s.height, s.width):
            return image
        if image.shape != (s.stereo_height, s.stereo_width):
            raise BadFrame(
                f"{self.url}: {what} frame {sequence} is {image.shape[1]}x{image.shape[0]}, "
                f"expected {s.width}x{s.height} or the stereo grid "
                f"{s.stereo_width}x{s.stereo_height}"
            )
        return np.asarray(cv2.resize(image, (s.width, s.height), interpolation=cv2.INTER_LINEAR))

    def _to_grid(self, depth: np.ndarray) -> np.ndarray:
        """Depth on the output grid. Only the 400P stereo grid is resized (repeated 2x2, aligned
        already); depth of any other size (a decimating preset, say) is refused, never resized."""
        s = self._link.settings if self._link is not None else None
        h, w = self._intrinsics().shape
        if depth.shape == (h, w):
            return np.ascontiguousarray(depth, np.uint16)
        if s is not None and depth.shape == (s.stereo_height, s.stereo_width):
            depth = np.repeat(np.repeat(depth, h // depth.shape[0], 0), w // depth.shape[1], 1)
            return np.ascontiguousarray(depth, np.uint16)
        raise BadFrame(
            f"{self.url}: depth frame is {depth.shape[1]}x{depth.shape[0]}, expected {w}x{h}"
            + (f" or the stereo grid {s.stereo_width}x{s.stereo_height}" if s else "")
        )

    def _capture_gray(self, mode: QualityMode) -> GrayFrame:
        return self._guard(lambda: self._gray(mode))

    def _capture_depth(self, mode: QualityMode) -> DepthFrame:
        return self._guard(lambda: self._depth(mode))

    def _capture_oneshot(self, mode: QualityMode) -> tuple[GrayFrame, DepthFrame]:
        return self._guard(lambda: self._oneshot(mode))


@dataclass(frozen=True)
class _Shot:
    """One exposure of the depth step: its depth and the rectified pair it was matched from."""

    depth: RawFrame
    left: RawFrame
    right: RawFrame


class _InOrder:
    """One stream read in order for the frames of given exposures. A frame read past the one
    asked for belongs to a later exposure, so it is held for that one; one older than it
    belongs to an exposure whose depth frame was lost, and is counted in ``passed``."""

    def __init__(self, read: Callable[[], RawFrame], tolerance_s: float) -> None:
        self._read = read
        self._tolerance_s = tolerance_s
        self._held: RawFrame | None = None
        self.passed = 0

    def at(self, stamp_s: float) -> RawFrame | None:
        """The frame of the exposure stamped ``stamp_s`` (RawFrame.stamp_device_s); None where
        the queue dropped it."""
        while True:
            frame = self._held if self._held is not None else self._read()
            self._held = None
            if abs(frame.stamp_device_s - stamp_s) <= self._tolerance_s:
                return frame
            if frame.stamp_device_s > stamp_s:
                self._held = frame
                return None
            self.passed += 1


def _mean(frames: list[RawFrame]) -> np.ndarray:
    """Per-pixel mean of 8-bit frames, summed in float64 and delivered as float32 (k / n rounded
    once, so a take's PNG at PAIR_UNITS_PER_DN holds it exactly)."""
    total = np.sum([f.data for f in frames], axis=0, dtype=np.float64)
    return np.asarray(total / len(frames), dtype=np.float32)


def _stated_exposure(frame: RawFrame) -> tuple[float, int] | None:
    """(exposure us, ISO) as the frame's own metadata states them; None unless it states both
    (a half-filled one, say ISO without time, counts as none)."""
    if frame.iso > 0 and frame.exposure_s > 0:
        return frame.exposure_s * 1e6, frame.iso
    return None


def realtime_minus_monotonic_ns() -> int:
    """CLOCK_REALTIME minus CLOCK_MONOTONIC, from the tightest of three bracketed reads: a
    thread switch between two clock reads would otherwise put milliseconds into a stamp."""
    best: tuple[int, int] | None = None
    for _ in range(3):
        m0 = time.monotonic_ns()
        r = time.time_ns()
        m1 = time.monotonic_ns()
        if best is None or m1 - m0 < best[0]:
            best = (m1 - m0, r - (m0 + m1) // 2)
    assert best is not None
    return best[1]


def settle_frames(levels: list[float], tolerance: float = 0.05) -> int:
    """How many leading values differ from the last by more than ``tolerance`` (relative), up
    to the last one that does: the frames before the level stays settled."""
    final = levels[-1]
    off = [abs(v - final) > tolerance * max(abs(final), 1.0) for v in levels]
    return max((i + 1 for i, o in enumerate(off) if o), default=0)


def average_depth(frames: list[np.ndarray]) -> np.ndarray:
    """Per-pixel mean of the valid (non-zero) samples of the device's frames, in its depth unit
    (DEPTH_UNITS_PER_M, 1/8 mm: settings.py says why); pixels valid in under half the frames
    are 0."""
    stack = np.stack([f.astype(np.float64) for f in frames])
    valid = stack > 0
    n = valid.sum(axis=0)
    mean = np.where(n > 0, stack.sum(axis=0) / np.maximum(n, 1), 0.0)
    mean[n * 2 < len(frames)] = 0.0
    return np.rint(mean).astype(np.uint16)
