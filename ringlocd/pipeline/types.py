"""Results of the localisation pipeline: small frozen dataclasses, JSON-ready via ``as_dict``."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

DETECTORS = ("onnx", "classical")  # the proposal stage's implementations (pipeline.detect)
DEFAULT_DETECTOR = "onnx"  # the learned detector (issue 4); classical stays for comparison

Vec3 = tuple[float, float, float]
Box = tuple[int, int, int, int]  # x, y, w, h in pixels


@dataclass(frozen=True)
class Detection:
    """A ring proposal: a box on the image, a score in 0..1 and where it came from."""

    box: Box
    score: float
    source: str  # "original" or "enhanced" (or "fused")

    @property
    def centre(self) -> tuple[float, float]:
        x, y, w, h = self.box
        return (x + w / 2.0, y + h / 2.0)


@dataclass(frozen=True)
class Quality:
    """How an estimate was obtained and how well it fits. Lengths in mm, edges in px."""

    method: str
    points: int  # ROI cloud points used by the registration
    top_points: int
    floor_points: int  # depth points the height was measured on
    # "hole" (skin seen through it), "skin" (around the ring, steep tilts) or "pair" (measured
    # on the IR pair: pipeline/pair.py)
    height_from: str
    fit_rms_mm: float  # top-face plane fit
    edge_rms_mm: float  # edge points about the fitted circles, in the top plane
    outer_radius_mm: float  # blur-corrected (edges.unblur_radii)
    hole_radius_mm: float
    blur_px: float  # the blur sigma the rim's gray profiles show (optics and pre-blur)
    r95_mm: float  # radius holding the true entry point with 95 % probability
    height_mm: float  # top face above the skin seen through the hole
    # Its sigma, where the measurement that decided states one (pipeline/height.py; the flat
    # look-alike bound of gate.check_height uses it); 0 where none did.
    height_sd_mm: float
    icp_fitness: float
    icp_rmse_mm: float
    icp_shift_mm: float  # how far registration moved the fit's top plane along the normal
    icp_slide_mm: float  # how far it moved the top centre in all (sliding is not trusted)
    motion_px: float = 0.0  # the ring's shift between the gray images around the depth step
    # The sigma the depth's rounding adds to the top plane along its normal: a face seen straight
    # on lies at one depth, and coarse steps (whole mm, disparity steps) round all of it one way.
    depth_rounding_mm: float = 0.0
    # The depth's step at the top face: the coarser of its unit and one frame's disparity step
    # there (QualityMode.disparity_grid), which depth_rounding_mm is the rounding of.
    depth_step_mm: float = 0.0
    # The sigma the stereo matcher's stated bias on the top face adds to it along its normal
    # (Intrinsics.matching_bias_px).
    matching_bias_mm: float = 0.0
    # How far the IR pair's right view lay off the left's rows at this ring (px, fitted with
    # the face: pipeline/pair.py); 0 where no pair measured the face. A value that grows over
    # days says the stereo calibration is moving.
    pair_rows_px: float = 0.0
    # Which measurement gave the top plane's offset and its tilt: "depth", or "pair" where the
    # IR pair measured it the more precisely (refine._better_top).
    offset_from: str = "depth"
    tilt_from: str = "depth"


@dataclass(frozen=True)
class RingPose:
    """One located ring in the camera frame (mm). ``normal`` points from the skin to the camera."""

    entry_point_mm: Vec3
    normal: Vec3 | None
    top_centre_mm: Vec3 | None
    quality: dict[str, Any]
    roi: Box
    # The entry point's covariance (mm^2, camera frame) and the radius that holds the true point
    # with 95 % probability; None where the method states none (the traditional baseline).
    cov_mm2: tuple[Vec3, Vec3, Vec3] | None = None
    r95_mm: float | None = None


@dataclass(frozen=True)
class Rejection:
    """A proposal that did not become a pose, and why."""

    reason: str
    roi: Box


@dataclass(frozen=True)
class FrameResult:
    """Everything the pipeline says about one gray/depth pair."""

    markers: tuple[RingPose, ...]
    rejected: tuple[Rejection, ...]
    latency_ms: dict[str, float] = field(default_factory=dict)
    # The fused proposals the detector made (full resolution), for hard-case mining and previews.
    proposals: tuple[Detection, ...] = ()

    def as_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict (tuples become lists); the proposals are left out."""
        out = asdict(self)
        out.pop("proposals")
        return out
