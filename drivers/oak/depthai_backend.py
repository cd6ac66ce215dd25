"""The real OAK backend on the depthai 3.x API. The only module that imports depthai.

v3, not v2: a pipeline is bound to a device (``dai.Pipeline(dai.Device(info))``), outputs give
queues directly (``output.createOutputQueue``), and the emitters are set in 0..1 with
``setIrLaserDotProjectorIntensity`` / ``setIrFloodLightIntensity``. Mono cameras are CAM_B (left)
and CAM_C (right); depth is aligned to the rectified left image, whose frames are the gray image.
The rectified pair (StereoDepth's ``rectifiedLeft`` and ``rectifiedRight``) comes at the stereo
grid's size; in the depth step it is the IR pair the depth was matched from (DepthFrame.pair).
settings.py says which v3 defaults we override and why.

What touches a device (``dai.Device``, ``dai.Pipeline`` and the device list) is injected through
:class:`DaiApi`, so tests run this module itself against a fake device while the configuration
objects, enums, queues and frames stay depthai's own.
"""

from __future__ import annotations

import datetime
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import depthai as dai
import numpy as np

from ringlocd.drivers.oak.backend import (
    DeviceLost,
    DeviceRecord,
    LinkIntrinsics,
    RawFrame,
    StreamSettings,
)
from ringlocd.drivers.oak.settings import (
    DECIMATION,
    DEPTH_UNITS_PER_M,
    MAX_RANGE_MM,
    MAX_RECONNECTION_ATTEMPTS,
)

log = logging.getLogger(__name__)

_STATES = {
    "X_LINK_BOOTED": "booted",
    "X_LINK_UNBOOTED": "unbooted",
    "X_LINK_BOOTLOADER": "bootloader",
    "X_LINK_FLASH_BOOTED": "flash_booted",
}
_SPEEDS = {
    "UNKNOWN": "unknown",
    "LOW": "low",
    "FULL": "full",
    "HIGH": "high",
    "SUPER": "super",
    "SUPER_PLUS": "super_plus",
}
# What a lost device looks like in depthai 3.x: a closed queue, an XLink error, or a RuntimeError
# whose text carries the XLink status.
_LOST_MARKERS = ("X_LINK", "Communication exception", "closed", "Closed connection")
FIRST_FRAME_S = 3.0  # how long connect waits for the first gray frame (its intrinsics)
QUEUE_FRAMES = 8  # each output queue's depth: about a quarter of a second at 30 fps
START = dai.CameraExposureOffset.START
RECTIFIED_LEFT = dai.StereoDepthConfig.AlgorithmControl.DepthAlign.RECTIFIED_LEFT


def _lost(exc: BaseException) -> bool:
    return isinstance(exc, dai.MessageQueue.QueueException | dai.XLinkError) or any(
        m in str(exc) for m in _LOST_MARKERS
    )


def _all_devices() -> list[Any]:
    return list(dai.Device.getAllAvailableDevices())


@dataclass(frozen=True)
class DaiApi:
    """The parts of depthai that reach a device: the real ones, or a test's fake device."""

    device: Callable[[Any], Any] = dai.Device
    pipeline: Callable[[Any], Any] = dai.Pipeline
    all_devices: Callable[[], list[Any]] = field(default=_all_devices)


def prepare_pipeline(pipeline: Any) -> None:
    """Pipeline-wide settings: no auto-calibration (settings.py says why)."""
    pipeline.setAutoCalibrationMode(dai.Pipeline.AutoCalibrationMode.OFF)


def configure_stereo(cfg: dai.StereoDepthConfig, s: StreamSettings) -> None:
    """Apply our settings over the preset's on a (real) StereoDepthConfig."""
    cfg.setConfidenceThreshold(s.confidence)
    cfg.setSubpixel(True)
    cfg.setSubpixelFractionalBits(s.subpixel_bits)
    cfg.setMedianFilter(getattr(dai.StereoDepthConfig.MedianFilter, s.median))
    control = cfg.algorithmControl
    control.depthUnit = dai.StereoDepthConfig.AlgorithmControl.DepthUnit.CUSTOM
    control.customDepthUnitMultiplier = DEPTH_UNITS_PER_M
    post = cfg.postProcessing
    post.decimationFilter.decimationFactor = DECIMATION
    post.spatialFilter.enable = s.spatial_filter
    post.temporalFilter.enable = False
    post.thresholdFilter.maxRange = round(MAX_RANGE_MM * DEPTH_UNITS_PER_M / 1000.0)


def scale_intrinsics(
    k: Any, size: tuple[int, int], out: tuple[int, int]
) -> tuple[float, float, float, float]:
    """fx, fy, cx, cy of a 3x3 matrix for a ``size`` (w, h) image, at ``out`` (w, h).

    By the plain size ratio, as depthai scales them (getCameraIntrinsics at 640x400 gives cx
    319.75 for 639.5 at 1280x800): 400P is the sensor binned 2x2 and our upsampling puts each
    binned pixel back over its four, so scaling back the same way gives the 800P numbers.
    """
    sx, sy = out[0] / size[0], out[1] / size[1]
    return float(k[0][0]) * sx, float(k[1][1]) * sy, float(k[0][2]) * sx, float(k[1][2]) * sy


class DepthaiLink:
    """A started pipeline: rectified left (gray), rectified right and depth queues, and the
    emitters."""

    def __init__(self, device_info: Any, settings: StreamSettings, api: DaiApi) -> None:
        self.settings = settings
        self._device = api.device(device_info)
        try:
            # Set before anything can fail: a device that drops out must end this link at once.
            self._device.setMaxReconnectionAttempts(MAX_RECONNECTION_ATTEMPTS)
            queues = self._build(api, settings)
            self._pipeline, self._left_q, self._right_q, self._depth_q, self._controls = queues
            self._pipeline.start()
            self._intr = self._read_intrinsics()
        except Exception:
            self._device.close()
            raise

    def _build(self, api: DaiApi, s: StreamSettings) -> tuple[Any, Any, Any, Any, list[Any]]:
        p = api.pipeline(self._device)
        prepare_pipeline(p)
        size = (s.stereo_width, s.stereo_height)
        left = p.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_B)
        right = p.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_C)
        for cam in (left, right):
            cam.initialControl.setManualExposure(s.exposure_us, s.iso)
        stereo = p.create(dai.node.StereoDepth).build(
            left.requestOutput(size, type=dai.ImgFrame.Type.GRAY8, fps=s.fps),
            right.requestOutput(size, type=dai.ImgFrame.Type.GRAY8, fps=s.fps),
            presetMode=getattr(dai.node.StereoDepth.PresetMode, s.preset),
        )
        stereo.setDepthAlign(RECTIFIED_LEFT)  # not a camera socket: CAM_B is the unrectified left
        stereo.setRectification(True)
        stereo.setExtendedDisparity(s.extended_disparity)
        stereo.setLeftRightCheck(True)
        # depthai divides by the board design's baseline unless told otherwise: depth 0.1-0.3 %
        # off the calibration's scale (0.5 mm at 400 mm for a 75.1 mm pair), and off the grid of
        # disparity steps the driver states from the calibrated baseline.
        stereo.setDisparityToDepthUseSpecTranslation(False)
        configure_stereo(stereo.initialConfig, s)
        # The three streams are read together in the depth step (camera.py matches them by
        # device stamp), so each queue holds as many frames as the longest wait between them.
        left_q, right_q, depth_q = (
            out.createOutputQueue(maxSize=QUEUE_FRAMES, blocking=False)
            for out in (stereo.rectifiedLeft, stereo.rectifiedRight, stereo.depth)
        )
        # Input queues exist only if made before the pipeline starts.
        controls = [cam.inputControl.createInputQueue() for cam in (left, right)]
        return p, left_q, right_q, depth_q, controls

    def _read_intrinsics(self) -> LinkIntrinsics:
        """From the first rectified-left frame's own transformation; else from CAM_C.

        The rectified left image has the *right* camera's intrinsics (CalibrationHandler: "Left
        Rectification = Intrinsics_right * R * inv(Intrinsics_left)"), never CAM_B's.
        """
        s = self.settings
        out = (s.width, s.height)
        baseline = self._read_baseline()
        msg = self._get(self._left_q, FIRST_FRAME_S)
        t = msg.getTransformation() if msg is not None else None
        if t is not None and t.isValid():
            fx, fy, cx, cy = scale_intrinsics(t.getIntrinsicMatrix(), t.getSize(), out)
            return LinkIntrinsics(fx, fy, cx, cy, "rectified-left frame transformation", baseline)
        log.warning("no rectified-left frame transformation; intrinsics from the CAM_C calibration")
        k = self._device.readCalibration().getCameraIntrinsics(dai.CameraBoardSocket.CAM_C, *out)
        fx, fy, cx, cy = scale_intrinsics(k, out, out)
        source = "calibration CAM_C (the rectified left's camera)"
        return LinkIntrinsics(fx, fy, cx, cy, source, baseline)

    def _read_baseline(self) -> float:
        """The stereo pair's baseline (mm) as calibrated, 0 where the calibration has no link
        between the two cameras. depthai's default (useSpecTranslation=True) is the board
        design's 75 mm; the calibration's is what this device measured, what its depth is
        computed with (``setDisparityToDepthUseSpecTranslation(False)`` in ``_build``), and so
        where one frame's depth steps lie (QualityMode.disparity_grid)."""
        cam = dai.CameraBoardSocket
        try:
            cal = self._device.readCalibration()
            mm = cal.getBaselineDistance(cam.CAM_C, cam.CAM_B, False, dai.LengthUnit.MILLIMETER)
        except RuntimeError as exc:
            log.warning("no stereo baseline in the calibration (%s); depth steps not stated", exc)
            return 0.0
        return float(mm) if np.isfinite(mm) and mm > 0 else 0.0

    def intrinsics(self) -> LinkIntrinsics:
        return self._intr

    def set_illumination(self, projector: float, flood: float) -> None:
        try:
            ok_p = self._device.setIrLaserDotProjectorIntensity(float(projector))
            ok_f = self._device.setIrFloodLightIntensity(float(flood))
        except Exception as exc:  # the emitters are on the device: a failure means it is gone
            if _lost(exc):
                raise DeviceLost(f"setting the IR emitters: {exc}") from None
            raise
        if not (ok_p and ok_f):
            raise DeviceLost("no IR driver answered (is this an OAK-D Pro?)")

    def set_exposure(self, exposure_us: int, iso: int) -> None:
        ctrl = dai.CameraControl()
        ctrl.setManualExposure(int(exposure_us), int(iso))
        try:
            for queue in self._controls:
                queue.send(ctrl)
        except Exception as exc:
            if _lost(exc):
                raise DeviceLost(f"setting the exposure: {exc}") from None
            raise

    def _get(self, queue: Any, timeout_s: float) -> Any:
        try:
            msg = queue.get(datetime.timedelta(seconds=timeout_s))
        except Exception as exc:
            if _lost(exc):
                raise DeviceLost(str(exc)) from None
            raise
        # A quiet queue on a closed device is a lost device, not a slow one.
        if msg is None and (self._device.isClosed() or not self._pipeline.isRunning()):
            raise DeviceLost("the device closed" if self._device.isClosed() else "pipeline stopped")
        return msg

    def _next(self, queue: Any, timeout_s: float) -> RawFrame | None:
        msg = self._get(queue, timeout_s)
        if msg is None:
            return None
        return RawFrame(
            np.asarray(msg.getFrame()),
            int(msg.getSequenceNum()),
            # The start of the exposure, so the settle test asks what light the frame began under.
            msg.getTimestamp(START).total_seconds(),
            msg.getTimestampDevice(START).total_seconds(),
            msg.getTimestampDevice().total_seconds(),
            msg.getExposureTime().total_seconds(),
            int(msg.getSensitivity()),
        )

    def next_left(self, timeout_s: float) -> RawFrame | None:
        return self._next(self._left_q, timeout_s)

    def next_right(self, timeout_s: float) -> RawFrame | None:
        return self._next(self._right_q, timeout_s)

    def next_depth(self, timeout_s: float) -> RawFrame | None:
        return self._next(self._depth_q, timeout_s)

    def usb_speed(self) -> str:
        return _SPEEDS.get(self._device.getUsbSpeed().name, "unknown")

    def calibration(self) -> str:
        if not self._device.isCalibrationAvailable():
            return "absent"
        # The EEPROM keeps the factory batch time, not a calibration date of its own.
        batch = int(self._device.readCalibration().getEepromData().batchTime)
        if batch <= 0:
            return "present (the EEPROM records no date)"
        day = datetime.datetime.fromtimestamp(batch, datetime.UTC).date()
        return f"present (factory batch of {day})"

    def chip_temperature_c(self) -> float:
        return float(self._device.getChipTemperature().average)

    def close(self) -> None:
        for step in (self._pipeline.stop, self._device.close):
            try:
                step()
            except (RuntimeError, dai.MessageQueue.QueueException) as exc:
                log.debug("closing the OAK device: %s", exc)  # a lost device: nothing to release


class DepthaiBackend:
    """Discovery and connection through depthai (or, in tests, a fake device behind DaiApi)."""

    def __init__(self, api: DaiApi | None = None) -> None:
        self._api = api or DaiApi()

    def list_devices(self) -> list[DeviceRecord]:
        out = []
        for info in self._api.all_devices():
            state = _STATES.get(info.state.name, info.state.name.lower())
            out.append(DeviceRecord(info.name, info.deviceId, state))
        return out

    def connect(self, device: DeviceRecord, settings: StreamSettings) -> DepthaiLink:
        info = dai.DeviceInfo(device.device_id or device.name)
        try:
            return DepthaiLink(info, settings, self._api)
        except Exception as exc:
            if _lost(exc):
                raise DeviceLost(str(exc)) from None
            raise
