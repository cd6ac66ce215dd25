"""Plain data that crosses the driver/core boundary: intrinsics, frames and ground truth.

Conventions (also in the README): the camera optical frame, millimetres, x right, y down,
z forward. Pixel (u, v) = (column, row), with pixel centres on integer coordinates, so a point
(x, y, z) projects to u = fx * x / z + cx, v = fy * y / z + cy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of the gray grid, which the depth map is registered to.

    ``depth_scale`` is depth units per metre, as in Open3D: 1000.0 means the uint16 depth is mm.
    ``registration_px`` is how well the depth map is registered to the gray grid (sigma, px): no
    residual of one frame can reveal it, so it is a calibration fact of the device, and each
    pose's uncertainty carries it (pipeline/uncertainty.py). The default is for a device whose
    registration has not been measured: right to the nearest pixel, the sigma of a uniform
    +-0.5 px error. ``source`` says where the numbers came from (a calibration, a frame's own
    transformation, the simulator), so a wrong source shows in camera.json and in health.
    ``baseline_mm`` is the stereo baseline the depth was matched over, 0 where it is not known
    (older takes, other sources): with a mode's sub-pixel bits it says which depths the device
    can deliver (QualityMode.disparity_grid), and so how coarsely one frame's depth is
    stepped.
    ``matching_bias_px`` is the stereo matcher's systematic disparity error on the ring's top face
    (sigma, px of the matching grid): a face 7 mm wide between two 3 mm steps is where a block
    matcher's window straddles the walls and its sub-pixel estimate locks toward whole pixels,
    and averaging frames does not remove either, so no residual shows it. Like the
    registration it is a fact of the device, and each pose carries it along the line of sight
    (z^2 / (f B) of depth per pixel: 0.24 mm at 400 mm). The default is for a matcher that has
    not been measured: what OpenCV's semi-global matcher leaves on our rings (the simulator's
    ``stereo=matched``, drivers/sim/stereo.py).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    depth_scale: float = 1000.0
    registration_px: float = 0.3
    source: str = ""
    baseline_mm: float = 0.0
    matching_bias_px: float = 0.1

    @property
    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, points: np.ndarray) -> np.ndarray:
        """Pixels (n, 2) of camera-frame points (n, 3) in mm."""
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        return np.column_stack(
            [self.fx * p[:, 0] / p[:, 2] + self.cx, self.fy * p[:, 1] / p[:, 2] + self.cy]
        )

    @property
    def shape(self) -> tuple[int, int]:
        """The (rows, columns) of every image on this grid."""
        return (self.height, self.width)

    def mm_per_unit(self) -> float:
        """Millimetres per depth unit (1.0 when ``depth_scale`` is 1000)."""
        return 1000.0 / self.depth_scale


@dataclass(frozen=True)
class MarkerTruth:
    """Ground truth for one ring, from the simulator: where the needle enters, and the ring axis."""

    entry_point_mm: tuple[float, float, float]
    normal: tuple[float, float, float]


@dataclass(frozen=True)
class DistractorTruth:
    """Ground truth for one look-alike (``kind`` is ``sticker`` or ``electrode``)."""

    kind: str
    centre_mm: tuple[float, float, float]
    normal: tuple[float, float, float]


@dataclass(frozen=True)
class Truth:
    """What the scene held when a frame was taken (only simulated sources and their takes)."""

    markers: tuple[MarkerTruth, ...]
    distractors: tuple[DistractorTruth, ...] = ()


@dataclass(frozen=True)
class GrayFrame:
    """A uint8 gray image (H x W) with its stamps.

    ``stamp_ns`` is CLOCK_REALTIME at the end of exposure; ``device_ns`` the device's own clock
    where it has one (None otherwise); ``seq`` increases by at least 1 per capture of a camera.
    ``exposure`` is the exposure the image had, as a multiple of its mode's (light collected x
    gain; Camera.set_exposure): 1.0 unless a source was asked for another and could give it.
    """

    image: np.ndarray
    seq: int
    stamp_ns: int
    mode: str
    device_ns: int | None = None
    truth: Truth | None = None
    exposure: float = 1.0


@dataclass(frozen=True)
class DepthFrame:
    """A uint16 depth map (H x W), 0 = invalid, in 1/depth_scale metre, on the gray grid.

    ``after`` is the gray image exposed right after this depth step (two-step acquisitions of a
    live source, or a take that recorded one). With the gray image before the depth step, it
    brackets the depth step in time, so the pipeline can see whether the body moved while depth
    was taken (pipeline/motion.py). None for oneshot, where gray and depth are one exposure.

    ``pair`` is the rectified IR pair (left, right; float32 H x W, the mean of the mode's frames)
    the depth was matched from, where the source delivers it: the pipeline then measures each
    ring's top plane on the images instead of the matcher's disparities (pipeline/pair.py).
    The simulator's ``stereo=matched``, the OAK driver and takes that recorded it do.
    """

    depth: np.ndarray
    seq: int
    stamp_ns: int
    mode: str
    device_ns: int | None = None
    truth: Truth | None = None
    after: GrayFrame | None = None
    pair: tuple[np.ndarray, np.ndarray] | None = None
