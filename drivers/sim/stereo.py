"""Depth the way the device makes it: block matching of the rendered IR pair (``stereo=matched``).

The simulator's own depth model (render.py) takes the true depth and adds the errors a stereo
matcher is known to make: noise growing as z^2, fattening, shadows, the disparity grid. That is
our model of a matcher, and the pipeline was tuned on it. With ``stereo=matched`` the depth instead
comes from an actual matcher run on what the OAK-D Pro's mono pair sees during the depth step: the
projector's dots on the scene (flood off, as drivers/oak/camera.py switches it), rendered from the
left camera and from the right one BASELINE_MM to its right, each with its own sensor noise. So its
errors are a matcher's, not ours: windows that straddle the ring's 3 mm walls, the walls smoothed
into ramps and the hole's skin pulled toward the face, the black matte surround (where the dots
are too dim to match) filled in by the smoothness penalty rather than left empty, pixel locking
of the sub-pixel disparity, and the search range's nearest depth (extended disparity's 190 px:
about 350 mm on the 800P grid; nearer, wrong matches far behind or none).

The matcher is OpenCV's semi-global block matcher, not the device's census-based engine, whose
parameters are not public; what is known of the device is applied as its settings say
(drivers/oak/settings.py): the mode's grid (400P matches on half-size images and is repeated back
to the output grid), its sub-pixel bits where they are coarser than OpenCV's 1/16 px, the 5x5
median of the modes that are not static, the left-right check, and the driver's mean of a
mode's frames.
The spatial filter of the static modes is not modelled. What this still shares with our own
renderer: the scene, its materials and the dot pattern (render.py).
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from ringlocd.drivers.oak import settings as oak_settings
from ringlocd.modes import QualityMode

# Extended disparity: the device's search covers 0-190 px (ringlocd/modes.py); OpenCV's must be a
# multiple of 16. Matched at full size here, which is the kinder of the two ways to do it.
SEARCH_PX = 192
BLOCK_PX = 5  # the matching window (px of the matching grid)
UNIQUENESS_PCT = 10  # the best cost must beat the second best by this much (a confidence test)
LR_CHECK_PX = 1  # left-right consistency (the device's LR check)
OPENCV_SUBPIXEL_BITS = 4  # OpenCV returns disparity in 1/16 px
# What this matcher leaves on the ring's top face (Intrinsics.matching_bias_px), measured with the
# gates lifted on 39 rings of 16 scenes (seeds 900-915: none of the bench's), 350-600 mm, 0-45
# deg, static_balance: the published entry point's error along the line of sight, in pixels of
# disparity (z^2 / (f B) mm each): rms 0.099 px, mean 0.026 px toward the camera (the top plane
# alone: rms 0.082 px).
# It is systematic, not noise: face-on rings lie too far (pixel locking on a face of one
# disparity), rings at 30-45 deg too near (the walls' window and the slope's foreshortening).
MATCHED_BIAS_PX = 0.10


@lru_cache(maxsize=1)
def _matcher() -> cv2.StereoSGBM:
    area = BLOCK_PX * BLOCK_PX
    return cv2.StereoSGBM.create(
        minDisparity=0,
        numDisparities=SEARCH_PX,
        blockSize=BLOCK_PX,
        P1=8 * area,
        P2=32 * area,
        disp12MaxDiff=LR_CHECK_PX,
        uniquenessRatio=UNIQUENESS_PCT,
        speckleWindowSize=0,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )


def disparity(left: np.ndarray, right: np.ndarray, mode: QualityMode) -> np.ndarray:
    """Disparity (px of the mode's matching grid, 0 = no match) of the 8-bit rectified pair,
    with the device's sub-pixel grid and the median its settings ask for (the modes that are not
    static)."""
    s = mode.depth_scale_px
    if s > 1:
        size = (left.shape[1] // s, left.shape[0] // s)
        left = cv2.resize(left, size, interpolation=cv2.INTER_AREA)
        right = cv2.resize(right, size, interpolation=cv2.INTER_AREA)
    raw = _matcher().compute(left, right)
    d = np.where(raw > 0, raw.astype(np.float32) / 2**OPENCV_SUBPIXEL_BITS, 0.0)
    bits = mode.subpixel_bits
    if bits < OPENCV_SUBPIXEL_BITS:
        d = np.rint(d * 2**bits) / 2**bits
    median = oak_settings.stream_settings(mode).median  # "MEDIAN_OFF" or "KERNEL_<n>x<n>"
    if median != "MEDIAN_OFF":
        d = cv2.medianBlur(d.astype(np.float32), int(median.removeprefix("KERNEL_").split("x")[0]))
    return np.asarray(d, dtype=np.float64)


def as_matched(image: np.ndarray, mode: QualityMode) -> np.ndarray:
    """``image`` as the mode's matching grid holds it, back on the output grid (float32): a 400P
    pair keeps only what its half-size images have, upsampled linearly (the frame contract's
    grid; DepthFrame.pair)."""
    s = mode.depth_scale_px
    img = image.astype(np.float32)
    if s == 1:
        return img
    h, w = img.shape
    small = cv2.resize(img, (w // s, h // s), interpolation=cv2.INTER_AREA)
    return np.asarray(cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR))


def depth_mm(
    left: np.ndarray, right: np.ndarray, mode: QualityMode, fx: float, baseline_mm: float
) -> np.ndarray:
    """Depth (mm, 0 = none) on the output grid from one matched pair: f B / d on the matching
    grid, whose focal length is fx / depth_scale_px, repeated back to the output grid."""
    s = mode.depth_scale_px
    d = disparity(left, right, mode)
    with np.errstate(divide="ignore"):
        z = np.where(d > 0, (fx / s) * baseline_mm / np.maximum(d, 1e-9), 0.0)
    if s > 1:
        z = np.repeat(np.repeat(z, s, axis=0), s, axis=1)
    return np.asarray(z)
