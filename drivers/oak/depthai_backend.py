"""The real OAK backend on the depthai 3.x API. The only module that imports depthai.

v3, not v2: a pipeline is bound to a device (``dai.Pipeline(dai.Device(info))``), outputs give
queues directly (``output.createOutputQueue``), and the emitters are set in 0..1 with
``setIrLaserDotProjectorIntensity`` / ``setIrFloodLightIntensity``. Mono cameras are CAM_B (left)
and CAM_C (right); depth is aligned to the rectified left image, whose frames are the gray image.
"""

from __future__ import annotations

import datetime
import logging
from typing import Any

import depthai as dai
import numpy as np
from ringlocd.drivers.oak.backend import DeviceLost, DeviceRecord, RawFrame, StreamSettings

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


def _lost(exc: BaseException) -> bool:
    return isinstance(exc, dai.MessageQueue.QueueException | dai.XLinkError) or any(
        m in str(exc) for m in _LOST_MARKERS
    )


class DepthaiLink:
    """A started pipeline: rectified left (gray) and depth queues, and the emitters."""

    def __init__(self, device_info: Any, settings: StreamSettings) -> None:
        self.settings = settings
        self._device = dai.Device(device_info)
        try:
            self._pipeline, self._gray_q, self._depth_q = self._build(settings)
            self._pipeline.start()
        except Exception:
            self._device.close()
            raise

    def _build(self, s: StreamSettings) -> tuple[Any, Any, Any]:
        p = dai.Pipeline(self._device)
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
        stereo.setDepthAlign(dai.CameraBoardSocket.CAM_B)
        stereo.setRectification(True)
        stereo.setExtendedDisparity(s.extended_disparity)
        stereo.setLeftRightCheck(True)
        cfg = stereo.initialConfig
        cfg.setConfidenceThreshold(s.confidence)
        cfg.setSubpixel(True)
        cfg.setSubpixelFractionalBits(s.subpixel_bits)
        cfg.setMedianFilter(getattr(dai.StereoDepthConfig.MedianFilter, s.median))
        cfg.postProcessing.spatialFilter.enable = s.spatial_filter
        cfg.postProcessing.temporalFilter.enable = s.temporal_filter
        gray_q = stereo.rectifiedLeft.createOutputQueue(maxSize=4, blocking=False)
        depth_q = stereo.depth.createOutputQueue(maxSize=8, blocking=False)
        return p, gray_q, depth_q

    def intrinsics(self) -> tuple[float, float, float, float]:
        s = self.settings
        k = self._device.readCalibration().getCameraIntrinsics(
            dai.CameraBoardSocket.CAM_B, s.width, s.height
        )
        return float(k[0][0]), float(k[1][1]), float(k[0][2]), float(k[1][2])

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

    def _next(self, queue: Any, timeout_s: float) -> RawFrame | None:
        try:
            msg = queue.get(datetime.timedelta(seconds=timeout_s))
        except Exception as exc:
            if _lost(exc):
                raise DeviceLost(str(exc)) from None
            raise
        if msg is None:
            if not self._pipeline.isRunning():
                raise DeviceLost("the pipeline stopped")
            return None
        data = np.asarray(msg.getFrame())
        return RawFrame(
            data,
            int(msg.getSequenceNum()),
            msg.getTimestamp().total_seconds(),
            msg.getTimestampDevice().total_seconds(),
        )

    def next_gray(self, timeout_s: float) -> RawFrame | None:
        frame = self._next(self._gray_q, timeout_s)
        s = self.settings
        if frame is not None and frame.data.shape != (s.height, s.width):
            # 400P modes match on 640x400; the gray image stays on the 800P grid of the contract
            import cv2

            big = cv2.resize(frame.data, (s.width, s.height), interpolation=cv2.INTER_LINEAR)
            frame = RawFrame(big, frame.sequence, frame.host_s, frame.device_s)
        return frame

    def next_depth(self, timeout_s: float) -> RawFrame | None:
        return self._next(self._depth_q, timeout_s)

    def usb_speed(self) -> str:
        return _SPEEDS.get(self._device.getUsbSpeed().name, "unknown")

    def close(self) -> None:
        for step in (self._pipeline.stop, self._device.close):
            try:
                step()
            except (RuntimeError, dai.MessageQueue.QueueException) as exc:
                log.debug("closing the OAK device: %s", exc)  # a lost device: nothing to release


class DepthaiBackend:
    """Discovery and connection through depthai."""

    def list_devices(self) -> list[DeviceRecord]:
        out = []
        for info in dai.Device.getAllAvailableDevices():
            state = _STATES.get(info.state.name, info.state.name.lower())
            out.append(DeviceRecord(info.name, info.deviceId, state))
        return out

    def connect(self, device: DeviceRecord, settings: StreamSettings) -> DepthaiLink:
        info = dai.DeviceInfo(device.device_id or device.name)
        try:
            return DepthaiLink(info, settings)
        except Exception as exc:
            if _lost(exc):
                raise DeviceLost(str(exc)) from None
            raise
