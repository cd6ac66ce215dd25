"""A fake OAK-D Pro *device* under the real depthai package, with depthai 3.12's habits.

Only what reaches hardware is fake: ``dai.Device``, ``dai.Pipeline`` and the device list, handed to
``drivers/oak/depthai_backend.py`` through its ``DaiApi``. Everything else the driver touches is
depthai's own: ``StereoDepthConfig``, ``CameraControl``, ``CalibrationHandler``, ``ImgFrame``,
``ImgTransformation``, the enums and the exceptions. So a setting depthai would take differently
from what we meant shows up here as it would on the device:

- **confidence** in v3's sense: a disparity is kept when its confidence is over the threshold;
  projector-lit pixels score 60-190, textureless ones 0-60 (and those that pass match wrongly,
  at 300 mm instead of the scene's 400);
- **presets**: DEFAULT and HIGH_DETAIL decimate depth by 2, as in 3.12;
- **sub-pixel disparity**: depth comes from a disparity on the configured 1/2^bits px grid,
  divided by the board design's baseline (75 mm) unless the driver asks for the calibrated one
  (75.1 mm) with ``setDisparityToDepthUseSpecTranslation(False)``, as in 3.12
  (``calibrated_baseline`` off: a calibration with no link between the stereo pair);
- **depth unit**: whole millimetres unless the config asks for a CUSTOM unit, as in 3.12, and
  nothing outside the threshold filter's range;
- **temporal filter**: when enabled it blends each depth frame with the previous output, so
  frames of the previous illumination carry forward;
- **alignment**: depth aligned to anything but RECTIFIED_LEFT lands 6 rows off the gray grid;
- **auto-calibration**: 3.12's default ON_START costs ``autocal_s`` at every pipeline start and
  counts a calibration write;
- **reconnection**: unless max reconnection attempts is 0, an unplugged device's queues go idle
  for ``reconnect_idle_s``; if it is back by then it has rebooted (emitters off, sequence numbers
  from 0), else its queues close;
- **light**: an emitter change takes effect ``light_delay_s`` late, and a frame shows the light
  in force when its exposure *started* (the timestamp is its end, as depthai's is);
- **400P**: the rectified images come at the stereo grid's size;
- **the rectified pair**: ``rectifiedLeft`` and ``rectifiedRight`` show the projector's dots on
  the scene's plane, the right one shifted by the plane's disparity (from the calibrated
  baseline, whatever depthai divides by); each stream has its own queue, which drops its own
  frames (every ``drop_right_every``-th right frame never arrives, as under a loaded link, and
  every ``drop_depth_every``-th depth frame; ``lost`` counts them); the
  right camera's sequence numbers may run ``right_sequence_offset`` off the others' and its
  stamps are 12 us late; both rectified images show their exposure's index at SEQUENCE_PX;
  ``rectify_rows_px`` puts the right view's rows that far (of 800P) below the left's (a stale
  calibration); depth frames state no exposure time, so their start-of-exposure stamps sit a
  whole exposure after the images' and only the stored stamps match;
- **exposure**: the gray level the flood gives goes with exposure time x ISO (LIT_DN at
  LIT_EXPOSURE), so a short exposure at a low ISO is dark; a CameraControl sent on a camera's
  ``inputControl`` queue takes effect ``control_delay_s`` late (a few frames, as the sensor's
  register update does), only on a queue made before the pipeline started; the sensor applies
  gain in steps of 1/16 (ISO 533 becomes 531.25), and each frame says the exposure and the ISO it
  had, unless ``exposure_metadata`` is off (then both read 0).

Frames are made when read (the newest the queue would hold, at ``fps``), not by a thread. Gray
pixel (0, 2) of the output grid (PROJECTOR_PX) is 255 when the projector lit the exposure and
(0, 12) (FLOOD_PX) the flood level in percent, so tests can see which light a frame had. The
top twentieth of the image is a black matte strip (dark in gray, no depth), so tests can see
whether depth is on the gray grid.
"""

from __future__ import annotations

import datetime
import threading
import time
from typing import Any

import cv2
import depthai as dai
import numpy as np

from ringlocd.drivers.oak.depthai_backend import DaiApi, DepthaiBackend

CAM_B_K = [[871.0, 0.0, 652.0], [0.0, 871.0, 390.5], [0.0, 0.0, 1.0]]  # unrectified left
CAM_C_K = [[880.0, 0.0, 639.5], [0.0, 880.0, 399.5], [0.0, 0.0, 1.0]]  # right = rectified left
# CAM_B to CAM_C (cm): as calibrated, and the board design's, which getBaselineDistance returns
# by default (useSpecTranslation=True).
CAM_B_TO_C_CM = [-7.51, 0.02, 0.01]
CAM_B_TO_C_SPEC_CM = [-7.5, 0.0, 0.0]
DEVICE_ID = "14442C10D13EABCE00"
DECIMATING_PRESETS = ("DEFAULT", "HIGH_DETAIL")
MISALIGNED_ROWS = 6
SCENE_MM = 400
PROJECTOR_PX = (0, 2)  # where, on the 1280x800 output grid, the gray image shows the light
FLOOD_PX = (0, 12)
SEQUENCE_PX = (12, 6)  # ... and where both rectified images show their sequence number (mod 256)
DOT_DN = 120  # a full projector dot's level, and the share of pixels that are dots
DOT_SHARE = 0.08
NOISE_FRAMES = 5  # distinct noise draws per stream, cycled by sequence number
RIGHT_STAMP_OFFSET_S = 12e-6
LIT_DN = 120  # what the full flood adds to the fake scene's gray level ...
LIT_EXPOSURE = 8000 * 400  # ... at this exposure time (us) x ISO
GAIN_STEPS = 16  # the sensor's analogue gain steps per unit of gain (ISO 100)


def _closed() -> Exception:
    return dai.MessageQueue.QueueException("MessageQueue was closed")


class FakeOak:
    """One fake OAK-D Pro on the bus: plug it, unplug it, and see what the driver did to it."""

    def __init__(
        self,
        present: bool = True,
        appear_after_s: float | None = None,
        speed: str = "SUPER",
        light_delay_s: float = 0.02,
        control_delay_s: float = 0.1,
        exposure_metadata: bool = True,
        reconnect_idle_s: float = 10.0,
        autocal_s: float = 2.5,
        temperature_c: float = 46.5,
        custom_depth_unit: bool = True,
        calibrated_baseline: bool = True,
        drop_right_every: int = 0,
        drop_depth_every: int = 0,
        right_sequence_offset: int = 0,
        rectify_rows_px: float = 0.0,
    ) -> None:
        self.present = present
        # A calibration gone stale (a knock, heat): the rectified right view's rows sit this far
        # below the left's, which neither the matcher nor the stored calibration knows.
        self.rectify_rows_px = rectify_rows_px
        self.drop_right_every = drop_right_every  # 0: the right queue loses nothing on its own
        self.drop_depth_every = drop_depth_every  # ... nor the depth queue
        self.lost = {"right": 0, "depth": 0}  # frames those two queues lost so far
        self.right_sequence_offset = right_sequence_offset
        self.custom_depth_unit = custom_depth_unit  # False: firmware that sends mm, asked or not
        self.calibrated_baseline = calibrated_baseline  # False: no stereo link in the EEPROM
        self.temperature_c = temperature_c
        self.speed = speed
        self.light_delay_s = light_delay_s
        self.control_delay_s = control_delay_s
        self.exposure_metadata = exposure_metadata
        self.reconnect_idle_s = reconnect_idle_s
        self.autocal_s = autocal_s
        self.generation = 0  # an unplug ends every device handle opened before it
        self.connects = 0
        self.calibration_writes = 0
        self.devices: list[FakeDevice] = []
        if appear_after_s is not None:
            self.present = False
            timer = threading.Timer(appear_after_s, self.plug)
            timer.daemon = True
            timer.start()

    def unplug(self) -> None:
        self.present = False
        self.generation += 1

    def plug(self) -> None:
        self.present = True

    def api(self) -> DaiApi:
        return DaiApi(device=self._device, pipeline=FakePipeline, all_devices=self._list)

    def backend(self) -> DepthaiBackend:
        """The real depthai backend, on this fake device."""
        return DepthaiBackend(self.api())

    def _list(self) -> list[Any]:
        if not self.present:
            return []
        info = dai.DeviceInfo("1.3")
        info.deviceId = DEVICE_ID
        info.state = dai.XLinkDeviceState.X_LINK_UNBOOTED
        return [info]

    def _device(self, info: Any) -> FakeDevice:
        if not self.present:
            raise RuntimeError(f"Cannot find any device with given deviceInfo ({info.name})")
        self.connects += 1
        dev = FakeDevice(self)
        self.devices.append(dev)
        return dev


class FakeDevice:
    """``dai.Device`` as the driver uses it."""

    def __init__(self, oak: FakeOak) -> None:
        self.oak = oak
        self._gen = oak.generation
        self._closed = False
        self.max_reconnection_attempts: int | None = None  # None: depthai's default (retry)
        self._light: list[tuple[float, float, float]] = [(-1e9, 0.0, 0.0)]  # (from, proj, flood)
        self.illumination_calls: list[tuple[float, float]] = []
        self._lost_at: float | None = None
        self._reboot_at: float | None = None  # frames restart (sequence 0) from here
        self.pipeline: FakePipeline | None = None

    # --- connection state ---------------------------------------------------------------------
    def _state(self) -> str:
        """open, idle (v3 reconnecting), or closed; an unplug is noticed lazily, on use."""
        if self._closed:
            return "closed"
        if self.oak.generation != self._gen and self._lost_at is None:
            self._lost_at = time.monotonic()
        if self._lost_at is None:
            return "open"
        if self.max_reconnection_attempts == 0:
            self._closed = True
            return "closed"
        if time.monotonic() - self._lost_at < self.oak.reconnect_idle_s:
            return "idle"
        if self.oak.present:  # it came back: rebooted, emitters off, counters from zero
            self._gen, self._lost_at = self.oak.generation, None
            self._reboot_at = time.monotonic()
            self._light.append((time.monotonic(), 0.0, 0.0))
            return "open"
        self._closed = True
        return "closed"

    def setMaxReconnectionAttempts(self, attempts: int, callback: Any = None) -> None:
        self.max_reconnection_attempts = int(attempts)

    def isClosed(self) -> bool:
        return self._state() == "closed"

    def close(self) -> None:
        self._closed = True

    def readCalibration(self) -> dai.CalibrationHandler:
        cal = dai.CalibrationHandler()
        cal.setCameraIntrinsics(dai.CameraBoardSocket.CAM_B, CAM_B_K, 1280, 800)
        cal.setCameraIntrinsics(dai.CameraBoardSocket.CAM_C, CAM_C_K, 1280, 800)
        if self.oak.calibrated_baseline:
            eye = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
            b, c = dai.CameraBoardSocket.CAM_B, dai.CameraBoardSocket.CAM_C
            cal.setCameraExtrinsics(b, c, eye, CAM_B_TO_C_CM, CAM_B_TO_C_SPEC_CM)
        return cal

    def getUsbSpeed(self) -> dai.UsbSpeed:
        return getattr(dai.UsbSpeed, self.oak.speed)

    def isCalibrationAvailable(self) -> bool:
        return True

    def getChipTemperature(self) -> dai.ChipTemperature:
        t = dai.ChipTemperature()
        t.average = self.oak.temperature_c
        return t

    # --- emitters -----------------------------------------------------------------------------
    def _set(self, projector: float | None, flood: float | None) -> bool:
        if self._state() == "closed":
            raise RuntimeError("Communication exception - possible device error/misconfiguration")
        _, p, f = self._light[-1]
        p = p if projector is None else projector
        f = f if flood is None else flood
        self._light.append((time.monotonic() + self.oak.light_delay_s, p, f))
        return True

    def setIrLaserDotProjectorIntensity(self, intensity: float) -> bool:
        self.illumination_calls.append((intensity, self._light[-1][2]))
        return self._set(intensity, None)

    def setIrFloodLightIntensity(self, intensity: float) -> bool:
        self.illumination_calls[-1] = (self.illumination_calls[-1][0], intensity)
        return self._set(None, intensity)

    def light_at(self, t: float) -> tuple[float, float]:
        p = f = 0.0
        for since, proj, fl in self._light:
            if since <= t:
                p, f = proj, fl
        return p, f


class FakePipeline:
    """``dai.Pipeline(device)``: nodes, auto-calibration, start and stop."""

    def __init__(self, device: FakeDevice) -> None:
        self.device = device
        device.pipeline = self
        self._host = dai.Pipeline(False)  # depthai's own auto-calibration setting and enum
        self.cameras: list[FakeCamera] = []
        self.stereo: FakeStereo | None = None
        self._running = False
        self.t0 = 0.0

    def setAutoCalibrationMode(self, mode: Any) -> None:
        self._host.setAutoCalibrationMode(mode)

    def getAutoCalibrationMode(self) -> Any:
        return self._host.getAutoCalibrationMode()

    def create(self, kind: Any) -> Any:
        if kind is dai.node.Camera:
            self.cameras.append(FakeCamera(self))
            return self.cameras[-1]
        if kind is dai.node.StereoDepth:
            self.stereo = FakeStereo(self)
            return self.stereo
        raise RuntimeError(f"the fake OAK has no {kind}")

    def start(self) -> None:
        if self.getAutoCalibrationMode() != dai.Pipeline.AutoCalibrationMode.OFF:
            self.device.oak.calibration_writes += 1
            time.sleep(self.device.oak.autocal_s)
        self.t0 = time.monotonic()
        self._running = True

    def stop(self) -> None:
        self._running = False

    def isRunning(self) -> bool:
        return self._running and self.device._state() != "closed"


class FakeCamera:
    def __init__(self, pipeline: FakePipeline) -> None:
        self.pipeline = pipeline
        self.initialControl = dai.CameraControl()
        self.inputControl = FakeControlInput(self)
        self.socket: Any = None
        self.fps = 30.0
        self.controls: list[tuple[float, dai.CameraControl]] = []  # (in force from, control)

    def control_at(self, t: float) -> dai.CameraControl:
        """The control in force for an exposure that starts at ``t``."""
        now = self.initialControl
        for since, ctrl in self.controls:
            if since <= t:
                now = ctrl
        return now

    def build(self, socket: Any) -> FakeCamera:
        self.socket = socket
        return self

    def requestOutput(self, size: tuple[int, int], type: Any, fps: float) -> tuple[int, int]:
        self.fps = float(fps)
        return size


class FakeControlInput:
    """A camera's ``inputControl``: its queue must exist before the pipeline starts."""

    def __init__(self, camera: FakeCamera) -> None:
        self.camera = camera

    def createInputQueue(self) -> FakeControlQueue:
        if self.camera.pipeline.isRunning():
            raise RuntimeError("Cannot create input queue after the pipeline was started")
        return FakeControlQueue(self.camera)


class FakeControlQueue:
    def __init__(self, camera: FakeCamera) -> None:
        self.camera = camera

    def send(self, ctrl: dai.CameraControl) -> None:
        device = self.camera.pipeline.device
        if device._state() == "closed":
            raise _closed()
        self.camera.controls.append((time.monotonic() + device.oak.control_delay_s, ctrl))


class FakeOutput:
    def __init__(self, stereo: FakeStereo, stream: str) -> None:
        self.stereo = stereo
        self.stream = stream

    def createOutputQueue(self, maxSize: int, blocking: bool) -> FakeQueue:
        return FakeQueue(self.stereo, self.stream, maxSize)


class FakeStereo:
    def __init__(self, pipeline: FakePipeline) -> None:
        self.pipeline = pipeline
        self.initialConfig = dai.StereoDepthConfig()
        self.align_camera: Any = None
        self.size = (1280, 800)
        self.preset: Any = None
        self.rectification = self.extended = self.lr_check = False
        self.spec_translation = True  # depthai 3.12's default for disparity to depth
        self.rectifiedLeft = FakeOutput(self, "gray")
        self.rectifiedRight = FakeOutput(self, "right")
        self.depth = FakeOutput(self, "depth")
        self._previous: np.ndarray | None = None
        self._rng = np.random.default_rng(0)
        self._pools: dict[tuple[str, tuple[int, int]], list[np.ndarray]] = {}
        self._depths: dict[tuple[Any, ...], np.ndarray] = {}

    def build(self, left: tuple[int, int], right: tuple[int, int], presetMode: Any) -> FakeStereo:
        self.size, self.preset = left, presetMode
        if presetMode.name in DECIMATING_PRESETS:
            self.initialConfig.postProcessing.decimationFilter.decimationFactor = 2
        return self

    def setDepthAlign(self, align: Any) -> None:
        if isinstance(align, dai.CameraBoardSocket):
            self.align_camera = align
        else:
            self.initialConfig.algorithmControl.depthAlign = align
            self.align_camera = None

    def setRectification(self, on: bool) -> None:
        self.rectification = on

    def setExtendedDisparity(self, on: bool) -> None:
        self.extended = on

    def setLeftRightCheck(self, on: bool) -> None:
        self.lr_check = on

    def setDisparityToDepthUseSpecTranslation(self, on: bool) -> None:
        self.spec_translation = on

    @property
    def aligned(self) -> bool:
        rectified_left = dai.StereoDepthConfig.AlgorithmControl.DepthAlign.RECTIFIED_LEFT
        return self.align_camera is None and (
            self.initialConfig.algorithmControl.depthAlign == rectified_left
        )

    # --- images ---------------------------------------------------------------------------------
    def disparity_px(self) -> float:
        """The scene plane's disparity on the stereo grid: the calibrated pair's geometry."""
        return CAM_C_K[0][0] * self.size[0] / 1280.0 * np.linalg.norm(CAM_B_TO_C_CM) * 10 / SCENE_MM

    def _noise(self, what: str, sequence: int, draw: Any) -> np.ndarray:
        """Frame ``sequence``'s sensor noise for ``what``, one of NOISE_FRAMES drawn once per
        grid: the host reads a frame in a millisecond, so the fake must not take longer to
        make one than the device's frame period."""
        key = (what, self.size)
        if key not in self._pools:
            w, h = self.size
            self._pools[key] = [draw(self._rng, (h, w)) for _ in range(NOISE_FRAMES)]
        return self._pools[key][sequence % NOISE_FRAMES]

    def _dot_pattern(self, side: str) -> np.ndarray:
        """The projector's dots on the plane as one camera sees them: the right one's view is
        the left one's shifted by the disparity (linearly between pixels)."""
        key = ("dots " + side, self.size)
        if key not in self._pools:
            w, h = self.size
            dots = np.random.default_rng(1).random((h, w + 2 * w // 5)) < DOT_SHARE
            dots = cv2.GaussianBlur(dots * float(DOT_DN), (0, 0), 0.8)
            d = self.disparity_px()
            k, a = int(d), d - int(d)
            view = (
                dots[:, :w]
                if side == "left"
                else (1 - a) * dots[:, k : k + w] + a * dots[:, k + 1 : k + 1 + w]
            )
            rows = self.pipeline.device.oak.rectify_rows_px * self.size[0] / 1280.0
            if side == "right" and rows:
                view = cv2.warpAffine(view, np.float64([[1, 0, 0], [0, 1, rows]]), (w, h))
            self._pools[key] = [view]
        return self._pools[key][0]

    def _rectified(
        self, side: str, sequence: int, projector: float, flood: float, exposure: float
    ) -> np.ndarray:
        w, h = self.size
        img = self._noise(side, sequence, lambda g, n: g.integers(20, 60, n, dtype=np.uint8))
        if projector > 0:
            key = (f"dots {side} {projector}", self.size)
            if key not in self._pools:
                self._pools[key] = [np.rint(projector * self._dot_pattern(side)).astype(np.uint8)]
            img = cv2.add(img, self._pools[key][0])  # saturating, as the sensor does
        img = cv2.add(img, min(round(LIT_DN * flood * exposure / LIT_EXPOSURE), 255))
        img[: h // 20] = 5
        c = w / 1280  # marks scale with the grid, so 400P upsampled still shows them
        img[round(8 * c) : round(16 * c), : round(16 * c)] = sequence % 256
        if side == "left":
            b = w // 160
            img[:2, :b] = 255 if projector > 0 else 0
            img[:2, b : 2 * b] = round(100 * flood)
        return img

    def image(
        self, stream: str, sequence: int, projector: float, flood: float, exposure: float
    ) -> np.ndarray:
        """The frame a stream shows under the given light; ``exposure`` is time (us) x ISO."""
        w, h = self.size
        strip = h // 20
        if stream in ("gray", "right"):
            side = "left" if stream == "gray" else "right"
            return self._rectified(side, sequence, projector, flood, exposure)
        cfg = self.initialConfig
        lit = projector > 0
        key = (sequence % NOISE_FRAMES, lit, self._config_key())
        temporal = cfg.postProcessing.temporalFilter.enable
        if key in self._depths and not temporal:
            return self._depths[key]
        if lit:
            depth = SCENE_MM + self._noise("depth", sequence, lambda g, n: g.normal(0, 0.5, n))
            conf = self._noise("lit", sequence, lambda g, n: g.uniform(60, 190, n))
        else:
            depth = np.full((h, w), 300.0)
            conf = self._noise("unlit", sequence, lambda g, n: g.uniform(0, 60, n))
        valid = conf > cfg.getConfidenceThreshold()  # v3: over the threshold is kept
        valid[: strip if self.aligned else strip + MISALIGNED_ROWS] = False
        spec = self.spec_translation or not self.pipeline.device.oak.calibrated_baseline
        baseline = float(np.linalg.norm(CAM_B_TO_C_SPEC_CM if spec else CAM_B_TO_C_CM)) * 10.0
        depth = np.where(valid, _on_disparity_grid(depth, w, cfg, baseline), 0.0)
        if cfg.postProcessing.temporalFilter.enable and self._previous is not None:
            prev = self._previous
            both = (depth > 0) & (prev > 0)
            depth = np.where(both, 0.4 * depth + 0.6 * prev, np.where(depth > 0, depth, prev))
        self._previous = depth
        d = max(1, int(cfg.postProcessing.decimationFilter.decimationFactor))
        out = _in_depth_unit(depth[::d, ::d], cfg, self.pipeline.device.oak.custom_depth_unit)
        self._depths[key] = out
        return out

    def _config_key(self) -> tuple[Any, ...]:
        """What the depth frame depends on beyond its noise and light (a frame is made once)."""
        cfg = self.initialConfig
        control, post = cfg.algorithmControl, cfg.postProcessing
        return (
            cfg.getConfidenceThreshold(),
            control.enableSubpixel,
            control.subpixelFractionalBits,
            control.depthUnit,
            control.customDepthUnitMultiplier,
            post.decimationFilter.decimationFactor,
            post.thresholdFilter.minRange,
            post.thresholdFilter.maxRange,
            self.aligned,
            self.spec_translation,
            self.size,
        )


def _on_disparity_grid(
    depth_mm: np.ndarray, width: int, cfg: dai.StereoDepthConfig, baseline_mm: float
) -> np.ndarray:
    """Depth from a disparity the matcher resolves to 1 / 2^bits px on its grid (``width`` px
    wide; CAM_C's focal length scaled to it) over ``baseline_mm``."""
    control = cfg.algorithmControl
    bits = int(control.subpixelFractionalBits) if control.enableSubpixel else 0
    f_b = CAM_C_K[0][0] * width / 1280.0 * baseline_mm * 2**bits
    return f_b / np.maximum(np.rint(f_b / np.maximum(depth_mm, 1.0)), 1.0)


def _in_depth_unit(
    depth_mm: np.ndarray, cfg: dai.StereoDepthConfig, honours_custom: bool
) -> np.ndarray:
    """Depth as the device sends it: in the configured unit (depthai's default, whole mm, unless
    CUSTOM and the firmware ``honours_custom``), 0 outside the threshold filter's range (in that
    unit). What the firmware does past the uint16 range is not documented; this fake saturates."""
    control = cfg.algorithmControl
    custom = dai.StereoDepthConfig.AlgorithmControl.DepthUnit.CUSTOM
    asked = control.depthUnit == custom and honours_custom
    per_m = control.customDepthUnitMultiplier if asked else 1000.0
    units = np.rint(depth_mm * (per_m / 1000.0))
    band = cfg.postProcessing.thresholdFilter
    units[(units < band.minRange) | (units > band.maxRange)] = 0.0
    return np.clip(units, 0, 65535).astype(np.uint16)


class FakeQueue:
    """An output queue of ``maxSize`` non-blocking: the newest frames; a slow reader loses the
    oldest. Frames are depthai ``ImgFrame`` objects."""

    def __init__(self, stereo: FakeStereo, stream: str, size: int) -> None:
        self.stereo = stereo
        self.stream = stream
        self.size = size
        self._cursor = 0
        self._epoch: float | None = None

    def get(self, timeout: datetime.timedelta) -> dai.ImgFrame | None:
        pipeline = self.stereo.pipeline
        dev = pipeline.device
        wait = timeout.total_seconds()
        state = dev._state()
        if state == "closed":
            raise _closed()
        if state == "idle":  # v3 reconnecting: the stream just goes quiet
            time.sleep(wait)
            return None
        epoch = dev._reboot_at or pipeline.t0
        if epoch != self._epoch:
            self._epoch, self._cursor = epoch, 0
        period = 1.0 / pipeline.cameras[0].fps
        now = time.monotonic()
        newest = int((now - epoch) / period) - 1  # frame k's exposure ends at epoch + (k+1)/fps
        k = max(self._cursor, newest - self.size + 1)
        every = {"right": dev.oak.drop_right_every, "depth": dev.oak.drop_depth_every}
        skipped = 0
        while every.get(self.stream) and k % every[self.stream] == 0:
            k += 1  # lost on the way: the next one is all this queue will get
            skipped += 1
        end = epoch + (k + 1) * period
        if end > now + wait:
            time.sleep(wait)
            return None
        if end > now:
            time.sleep(end - now)
        if dev._state() == "closed":
            raise _closed()
        self._cursor = k + 1
        if skipped:
            dev.oak.lost[self.stream] += skipped
        return self._frame(k, end, period)

    def _frame(self, k: int, end: float, period: float) -> dai.ImgFrame:
        pipeline = self.stereo.pipeline
        # The exposure in force one frame period before the end: the start of the longest one.
        control = pipeline.cameras[0].control_at(end - period)
        exposure = control.getExposureTime()
        projector, flood = pipeline.device.light_at(end - exposure.total_seconds())
        iso = round(control.getSensitivity() * GAIN_STEPS / 100) * 100 / GAIN_STEPS
        data = self.stereo.image(
            self.stream, k, projector, flood, exposure.total_seconds() * 1e6 * iso
        )
        frame = dai.ImgFrame()
        gray8 = self.stream != "depth"
        frame.setType(dai.ImgFrame.Type.GRAY8 if gray8 else dai.ImgFrame.Type.RAW16)
        frame.setWidth(data.shape[1])
        frame.setHeight(data.shape[0])
        frame.setFrame(data)
        right = self.stream == "right"
        # The right camera keeps its own counter (``right_sequence_offset`` off the others', as
        # depthai-ros#441 saw) and its exposure starts microseconds off the left's.
        frame.setSequenceNum(k + (pipeline.device.oak.right_sequence_offset if right else 0))
        end += RIGHT_STAMP_OFFSET_S if right else 0.0
        settings = frame.cam
        # Depth frames state no exposure here: whether depthai copies it from the inputs is not
        # documented, so their start-of-exposure stamps are their stamps (the driver must match
        # the streams on the stamps they share).
        said = pipeline.device.oak.exposure_metadata and self.stream != "depth"
        settings.exposureTimeUs = int(exposure.total_seconds() * 1e6) if said else 0
        settings.sensitivityIso = round(iso) if said else 0
        frame.cam = settings
        frame.setTimestamp(datetime.timedelta(seconds=end))
        frame.setTimestampDevice(datetime.timedelta(seconds=end - pipeline.t0 + 100.0))
        w, h = self.stereo.size
        k_rect = [
            [v * (w / 1280 if i == 0 else h / 800) for v in row] for i, row in enumerate(CAM_C_K)
        ]
        k_rect[2] = [0.0, 0.0, 1.0]
        frame.setTransformation(dai.ImgTransformation(data.shape[1], data.shape[0], k_rect))
        return frame
