"""Quality mode -> OAK-D Pro settings. The mode table (ringlocd/modes.py) decides the stereo grid,
the preset, extended disparity, the frames averaged and the exposure; this adds what only the
device needs. 400P halves the stereo grid; at 400 mm, 800P needs extended disparity (without it
the minimum depth is about 700 mm).
"""

from __future__ import annotations

from ringlocd.drivers.oak.backend import StreamSettings

from ringlocd.modes import QualityMode

OUTPUT = (1280, 800)  # every mode delivers on the 800P rectified-left grid (the contract)
STEREO_GRID = {"800P": (1280, 800), "400P": (640, 400)}
FPS = 30.0
ISO = 400
# Frames exposed after an illumination switch is commanded: the LED driver settles within one
# frame, so the first frame that *started* after the switch is clean. At 30 fps that costs about
# two frame periods (~67 ms) per switch, which the mode table's gray_s and depth_s include.
SETTLE_FRAMES = 2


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
        subpixel_bits=5 if static else 3,
        median="MEDIAN_OFF" if static else "KERNEL_5x5",  # the median works only with 3 bits
        spatial_filter=static,
        temporal_filter=mode.depth_frames > 1,
        confidence=200 if static else 230,
        exposure_us=mode.gray_exposure_us,
        iso=ISO,
        fps=FPS,
    )
