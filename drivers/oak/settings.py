"""Quality mode -> OAK-D Pro settings. The mode table (ringlocd/modes.py) decides the stereo grid,
the preset, extended disparity, the frames averaged and the exposure; this adds what only the
device needs. 400P halves the stereo grid; at 400 mm, 800P needs extended disparity (without it
the minimum depth is about 700 mm).

What depthai v3 would otherwise decide for us, and why we set it (depthai_backend.py applies it):

- **Confidence.** In v3 a disparity is kept when its confidence is *over* the threshold (255 is
  the most confident; the default is 55). v2 counted the other way, so v2's 200 is v3's 55.
- **Decimation 1.** The DEFAULT and HIGH_DETAIL presets decimate by 2; 800P depth would arrive as
  640x400. Depth of any other size than the mode's stereo grid is refused (BadFrame).
- **Depth in 1/8 mm** (``DEPTH_UNITS_PER_M``), not whole millimetres, and invalid beyond
  ``MAX_RANGE_MM``.
- **Temporal filter off.** It carries depth from frames of the previous illumination forward; the
  driver averages the mode's frames itself (camera.py).
- **Alignment** to the rectified left image, the frame the gray image comes from.
- **Auto-calibration off.** v3's default (ON_START) runs 2.5-25 s at every pipeline build (every
  mode change) and may write a user calibration to the device.
- **Gain per mode.** ``setManualExposure`` takes an exposure and an ISO, and the image's
  brightness goes with their product. The mode table shortens the exposure for motion (2000 us in
  dynamic_fast against 8000 us static); at one ISO for all modes a dynamic_fast ring would sit at a
  quarter of the level every stage was made for. The ISO makes up the exposure's shortfall
  (``QualityMode.gray_gain``), within the OV9282's 100..1600.
- **No reconnection.** v3 retries a lost device for up to 10 s while the streams just go idle,
  and a device that comes back has rebooted (emitters off, sequence numbers at zero). We stop at
  the loss instead, and the daemon's reopen rebuilds everything.
"""

from __future__ import annotations

from ringlocd.drivers.oak.backend import StreamSettings
from ringlocd.errors import ConfigError
from ringlocd.modes import REFERENCE_ISO, QualityMode

OUTPUT = (1280, 800)  # every mode delivers on the 800P rectified-left grid (the contract)
STEREO_GRID = {"800P": (1280, 800), "400P": (640, 400)}
FPS = 30.0
ISO_RANGE = (100, 1600)  # what the OV9282 mono sensors accept (depthai's CameraControl)
# Frames exposed after an illumination switch is commanded: a frame is clean when its exposure
# *started* this many frame periods after the command (the LED driver's settling and the command's
# trip over XLink fit in it). At 30 fps that costs about two frame periods (~67 ms) per switch,
# which the mode table's gray_s and depth_s include.
SETTLE_FRAMES = 2
# A runtime exposure change reaches the sensor some frames after it is sent. Frames that say what
# exposure they had are judged by that, within EXPOSURE_MATCH of the product exposure x ISO: the
# sensor applies time and gain in steps and reports what it applied (533 may come back as 531),
# and the smallest change the controller ever asks for is 22 % (ringlocd/exposure.py: from the
# band's edge, 230 DN, to 180), so 5 % tolerates the steps and still tells old from new. Frames
# that say nothing are discarded for CONTROL_SETTLE_FRAMES frame periods after a change: twice a
# light switch's wait, an assumption until a device is measured (`ringlocd check`'s exposure line
# fails when the control does not land).
CONTROL_SETTLE_FRAMES = 4
EXPOSURE_MATCH = 0.05
# v3 confidence (over the threshold is kept). Static modes keep what v2's 200 kept; dynamic modes,
# whose single frames are not averaged, are more lenient, as v2's 230 was.
CONFIDENCE = {"static": 55, "dynamic": 25}
DECIMATION = 1
# The depth unit (Intrinsics.depth_scale: units per metre), 1/8 mm, set on the device (depthai's
# CUSTOM depth unit, customDepthUnitMultiplier) and kept by the driver's mean of a mode's frames.
# In whole millimetres (depthai's default) a ring seen face-on near the camera rounds one way: its
# flat top lies at one depth, and once the noise is small against the step (0.1-0.3 mm at
# 300-400 mm) its samples no longer straddle two steps. Rounding the mean of 8 frames to mm put
# the top face 0.18-0.22 mm off at 315 mm on the simulator; rounding each frame to mm, 0.05-0.07
# mm (0.16 mm rms at 0.14 mm of noise per frame). At 1/8 mm the sawtooth is gone wherever the
# noise is over 0.04 mm.
DEPTH_UNITS_PER_M = 8000.0
# Depth beyond this is invalidated on the device (its threshold filter). The camera looks at a
# patient 0.3-0.7 m away; the cap keeps the unit's uint16 range (8.19 m at 1/8 mm) from ever
# being reached, since what the firmware sends for depth past that range is not documented.
MAX_RANGE_MM = 4000.0
MAX_RECONNECTION_ATTEMPTS = 0


def gray_iso(mode: QualityMode) -> int:
    """The ISO that makes ``mode``'s gray exposure as bright as the reference one; ConfigError
    where the sensor cannot reach it (a mode whose exposure is too short or too long)."""
    iso = round(REFERENCE_ISO * mode.gray_gain)
    if not ISO_RANGE[0] <= iso <= ISO_RANGE[1]:
        raise ConfigError(
            f"mode {mode.name}: a {mode.gray_exposure_us} us exposure needs ISO {iso}, outside "
            f"the sensor's {ISO_RANGE[0]}..{ISO_RANGE[1]}"
        )
    return iso


def exposure_for(mode: QualityMode, scale: float) -> tuple[int, int]:
    """(exposure us, ISO) that expose ``mode``'s gray image at ``scale`` x its own exposure.

    Darker by a shorter exposure at the mode's gain (less motion blur, the same noise per
    electron); brighter by gain alone, up to the sensor's ISO limit, because the mode's exposure
    is its motion budget. So dynamic_fast, already at ISO 1600, cannot be brightened."""
    iso = gray_iso(mode)
    if scale <= 1.0:
        return max(1, round(mode.gray_exposure_us * scale)), iso
    return mode.gray_exposure_us, min(ISO_RANGE[1], round(iso * scale))


def exposure_scale(mode: QualityMode, exposure_us: float, iso: float) -> float:
    """What ``exposure_us`` at ``iso`` is, as a multiple of ``mode``'s own gray exposure."""
    return float(exposure_us * iso) / float(mode.gray_exposure_us * gray_iso(mode))


def stream_settings(mode: QualityMode) -> StreamSettings:
    """The pipeline settings for ``mode``."""
    sw, sh = STEREO_GRID[mode.depth_resolution]
    static = mode.name.startswith("static")
    return StreamSettings(
        width=OUTPUT[0],
        height=OUTPUT[1],
        stereo_width=sw,
        stereo_height=sh,
        extended_disparity=mode.extended_disparity,
        preset=mode.stereo_preset,
        subpixel_bits=mode.subpixel_bits,
        median="MEDIAN_OFF" if static else "KERNEL_5x5",  # the median works only with 3 bits
        spatial_filter=static,
        confidence=CONFIDENCE["static" if static else "dynamic"],
        exposure_us=mode.gray_exposure_us,
        iso=gray_iso(mode),
        fps=FPS,
    )
