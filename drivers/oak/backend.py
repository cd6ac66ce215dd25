"""The boundary between the OAK driver and depthai: what the driver needs, nothing more.

The real implementation (depthai_backend.py) and the test fake implement these protocols and
raise :class:`DeviceLost` for every fault that means the device is gone (a closed queue, an
X_LINK_ERROR, a pipeline that stopped), so the driver's logic is the same for both.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


class DeviceLost(Exception):
    """The device went away (unplugged, crashed, queue closed). The message says how."""


@dataclass(frozen=True)
class DeviceRecord:
    """One device as discovery reports it. ``name`` is the USB port path (``"1.3"``)."""

    name: str
    device_id: str
    state: str  # booted, unbooted, bootloader, flash_booted, ...


@dataclass(frozen=True)
class RawFrame:
    """A frame as the device delivers it; times are seconds."""

    data: np.ndarray
    sequence: int  # the device's own frame counter
    host_s: float  # host-synced start of the exposure (time.monotonic() clock)
    device_s: float  # the device's own clock, at the same moment
    # The device clock's stamp as depthai stores it: the one moment every stream of one
    # exposure shares. (The start-of-exposure stamps above are it minus the frame's stated
    # exposure time, and a stream that states none, depth perhaps, would sit a whole exposure
    # off the others: 8 ms, a quarter of a frame period at 30 fps.)
    stamp_device_s: float
    exposure_s: float = 0.0  # so the end of the exposure, which frame stamps mean, is known
    iso: int = 0  # the gain the frame was taken at (0: the frame does not say)


@dataclass(frozen=True)
class StreamSettings:
    """Everything that needs a pipeline (re)build when it changes."""

    width: int  # output grid: the rectified left mono image, as the camera contract delivers it
    height: int
    stereo_width: int  # grid stereo matching runs on (400P or 800P)
    stereo_height: int
    extended_disparity: bool
    preset: str  # dai.node.StereoDepth.PresetMode name
    subpixel_bits: int
    median: str  # MEDIAN_OFF, KERNEL_3x3, KERNEL_5x5, KERNEL_7x7
    spatial_filter: bool
    confidence: int  # v3 scale 0..255: disparities more confident than this are kept
    exposure_us: int
    iso: int
    fps: float


@dataclass(frozen=True)
class LinkIntrinsics:
    """Pinhole intrinsics of the rectified left image at the output size, and where they came
    from (recorded in camera.json and health, so a wrong source is visible); the stereo
    baseline from the device's calibration (mm, 0 where it holds none)."""

    fx: float
    fy: float
    cx: float
    cy: float
    source: str
    baseline_mm: float = 0.0


class OakLink(Protocol):
    """A running pipeline on one device."""

    settings: StreamSettings

    def intrinsics(self) -> LinkIntrinsics:
        """The rectified left image's intrinsics at the output size."""
        ...

    def set_illumination(self, projector: float, flood: float) -> None:
        """Dot projector and flood light intensities, 0..1."""
        ...

    def set_exposure(self, exposure_us: int, iso: int) -> None:
        """Both mono cameras' manual exposure from now on. The sensors take it some frames
        later, so frames say what they had (RawFrame.exposure_s, RawFrame.iso)."""
        ...

    def next_left(self, timeout_s: float) -> RawFrame | None:
        """The next rectified-left frame (uint8, on the stereo grid: the gray image, and the
        left of the IR pair), or None after ``timeout_s``."""
        ...

    def next_right(self, timeout_s: float) -> RawFrame | None:
        """The next rectified-right frame (uint8, on the stereo grid), or None."""
        ...

    def next_depth(self, timeout_s: float) -> RawFrame | None:
        """The next depth frame (uint16 in the depth unit, aligned to rectified left), or None.
        The three streams of one exposure share one device stamp (``stamp_device_s``), not
        always one sequence number; each queue drops its own oldest frames when the host falls
        behind."""
        ...

    def usb_speed(self) -> str:
        """``super``, ``high`` (USB2), ... as depthai reports it."""
        ...

    def calibration(self) -> str:
        """``present (...)`` with what the EEPROM says of its date, or ``absent``."""
        ...

    def chip_temperature_c(self) -> float:
        """The chip's average temperature."""
        ...

    def close(self) -> None:
        """Stop the pipeline and release the device (idempotent, never raises)."""
        ...


class OakBackend(Protocol):
    """Discovery and connection."""

    def list_devices(self) -> list[DeviceRecord]:
        """Devices that can be connected to now."""
        ...

    def connect(self, device: DeviceRecord, settings: StreamSettings) -> OakLink:
        """Build and start a pipeline; raises DeviceLost or RuntimeError when it cannot."""
        ...
