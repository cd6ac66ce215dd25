"""The refined method for one ROI: fit (stage 5), register (6) and gate (7).

Inputs are the BLOB analysis of the ROI and its masked depth pixels; the output is a RingPose or a
Rejection whose reason names the gate that failed. No clock, camera or global state.

Order of work, and why:

1. A first plane through the top face, from pixels the blob's ellipses say are on it.
2. A first height of that plane above the skin seen through the hole. A flat sticker or an
   electrode fails here, on its 3D shape, before anything else can reject it for a lesser reason.
3. Sub-pixel gray edges of the rim and the hole, back-projected onto the plane, and one centre
   with two radii fitted to both (exact perspective correction; see fit.py). Where a wall moves
   the outline seen (tilted rings), that stretch of the edge is left out.
4. Depth reselected in 3D around that centre (radial bands stay clear of the walls at any tilt),
   the plane refitted, the edges back-projected again, the height measured again. Where the
   frame carries the IR pair the depth was matched from, the top plane is measured on the
   images too (pair.py), and its offset and its tilt each come from whichever of the two
   measurements states it the more precisely (_better_top); the height is measured on the
   images through the hole, where they show enough of it.
5. ICP against the template, started from the fit; it gives the plane's distance and a first
   normal, which the outline then refines (the cone fit, cone.py); the lateral centre is the
   cone's.
6. The gates.

Where the acquisition brought a gray image after the depth step, the gray edges are first moved
half-way along the ring's shift between the two gray images (motion.py), so the circles describe
the ring during the depth step, and the covariance carries the rest of that motion.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, replace

import numpy as np

from ringlocd.frames import Intrinsics
from ringlocd.geometry import RING
from ringlocd.modes import DisparityGrid
from ringlocd.pipeline import edges, fillet
from ringlocd.pipeline.cloud import axis_distance, back_project, pixel_rays
from ringlocd.pipeline.cone import Cone, fit_cone
from ringlocd.pipeline.coregister import Shift, estimate_shift
from ringlocd.pipeline.fit import (
    Circles,
    Plane,
    fit_concentric,
    fit_plane,
    mad_scale,
    plane_basis,
    radial_response,
    robust_mean,
)
from ringlocd.pipeline.gate import GateLimits, check_height, check_radii, check_registration
from ringlocd.pipeline.height import Height, decide, hole_sd
from ringlocd.pipeline.mask import Blob, Ellipse, despeckle_disc_px
from ringlocd.pipeline.numeric import norms
from ringlocd.pipeline.pair import PairCrops, PairPlane, top_from_pair
from ringlocd.pipeline.register import pose_matrix, register
from ringlocd.pipeline.types import Quality, Rejection, RingPose
from ringlocd.pipeline.uncertainty import (
    depth_inflation,
    disparity_rounding,
    entry_covariance,
    motion_covariance,
    noise_before_rounding,
    plane_covariance,
    r95,
    rounding_covariance,
)

WALL_TOLERANCE_MM = 0.05  # edge points whose outline a wall moves more than this are left out
EDGE_MARGIN_PX = 2.0  # depth pixels this close to an edge are mixed; keep them out of the fits
# Radial bands (mm from the ring axis) for the top face and for the floor seen through the hole:
# clear of the walls (at 5 and 12 mm) by more than the centre's uncertainty.
TOP_BAND_MM = (RING.hole_radius_mm + 1.0, RING.outer_radius_mm - 1.0)
FLOOR_RADIUS_MM = RING.hole_radius_mm - 1.2
# At steep tilts the stereo pair cannot see into the hole; then the skin just outside the ring is
# the reference instead (the ring is pressed flat onto it).
SKIN_BAND_MM = (RING.outer_radius_mm + 1.0, RING.outer_radius_mm + 5.0)
# The first height only has to tell a ring from flat or domed look-alikes; the final gate is tight.
FIRST_HEIGHT_MM = (1.0, 2 * RING.height_mm)

Lap = Callable[[str], None]


class _Reject(Exception):
    """Raised inside this module to leave the ROI with a reason; never escapes refine_ring."""


class _TooFewTopPoints(_Reject):
    """The top face has too little depth: refine_ring says why where the stereo search cannot
    reach the ring (_beyond_search)."""

    def __init__(self, top: np.ndarray, limits: GateLimits) -> None:
        n = int(top.sum())
        super().__init__(f"too few depth points on the top face ({n} < {limits.min_top_points})")


def _inside(e: Ellipse, u: np.ndarray, v: np.ndarray, margin_px: float) -> np.ndarray:
    return e.level(u, v) < 1.0 - margin_px / max(min(e.a, e.b), 1.0)


def _outside(e: Ellipse, u: np.ndarray, v: np.ndarray, margin_px: float) -> np.ndarray:
    return e.level(u, v) > 1.0 + margin_px / max(min(e.a, e.b), 1.0)


@dataclass(frozen=True)
class _Edges:
    """Sub-pixel edge pixels of the rim and the hole (full-image coordinates, (N, 2)), the blur
    sigma (px) the rim's profiles show, and how bright what lies beyond each edge is relative to
    the top face (the fillet model's background, fillet.py)."""

    rim: np.ndarray
    hole: np.ndarray
    blur_px: float
    rim_dark: float
    hole_dark: float


def _find_edges(gray: np.ndarray, blob: Blob, speckle: bool) -> _Edges:
    assert blob.hole is not None
    patch = edges.prepare(gray, blob.roi, despeckle_disc_px(blob.annulus_px) if speckle else None)
    origin = (blob.roi[0], blob.roi[1])
    # Wide enough that a 2.5 px PSF's gradient fits whole (+-1.8 sigma), for the blur estimate
    # and the edge's moment; the hole's reaches half its radius at most (a 3 px limit cut
    # the moment short and moved the hole's centre 0.04 mm away from the camera at 30-45 deg).
    half_o = max(6.0, 0.3 * min(blob.outer.a, blob.outer.b))
    half_h = max(1.5, min(5.0, 0.5 * min(blob.hole.a, blob.hole.b)))
    rim, _, blur = edges.edge_points(patch, origin, blob.outer, -1, half_o)
    hole, _, _ = edges.edge_points(patch, origin, blob.hole, +1, half_h)
    if min(len(rim), len(hole)) < 12:
        raise _Reject(f"too few gray edge points (rim {len(rim)}, hole {len(hole)})")
    # The backgrounds are sampled clear of the blur: beyond the rim by the search's half-length,
    # and half-way into the hole.
    top, beyond = edges.side_levels(patch, origin, blob.outer, half_o, half_o)
    floor, _ = edges.side_levels(patch, origin, blob.hole, 0.5 * min(blob.hole.a, blob.hole.b), 0)
    return _Edges(
        rim,
        hole,
        float(np.nanmedian(blur)) if np.isfinite(blur).any() else 1.0,
        beyond / max(top, 1e-6),
        floor / max(top, 1e-6),
    )


def _view(centre: np.ndarray, normal: np.ndarray) -> tuple[float, float, np.ndarray]:
    """How a plane with ``normal`` through ``centre`` is seen: cos and sin of its tilt from the
    line of sight, and the in-plane part of the direction toward the camera (length sin)."""
    toward = -centre / np.linalg.norm(centre)
    cos_t = float(toward @ normal)
    in_plane = toward - normal * cos_t
    return cos_t, float(np.linalg.norm(in_plane)), in_plane


def _hidden_wall(
    plane_pts: np.ndarray, centre: np.ndarray, normal: np.ndarray, radius: float, rim: bool
) -> np.ndarray:
    """Keep edge points where the boundary seen is the top face's own edge.

    Seen at a tilt theta, a wall's skin-side circle appears, in the top plane, shifted by
    s = height * tan(theta) toward the camera. The white blob's outline is the union of the top
    rim and that shifted circle, and the dark hole seen is their intersection; so in direction d
    (dot product with the in-plane direction toward the camera) the outline leaves the true edge
    by max(0, r(d) - R) on the rim and max(0, R - r(d)) on the hole, where r(d) is the distance
    to the shifted circle. Points where that exceeds WALL_TOLERANCE_MM are left out.
    """
    cos_t, sin_t, in_plane = _view(centre, normal)
    shift = RING.height_mm * sin_t / max(cos_t, 1e-6)
    if shift <= WALL_TOLERANCE_MM:
        return np.ones(len(plane_pts), dtype=bool)
    radial = plane_pts - centre
    radial /= np.maximum(norms(radial, axis=1, keepdims=True), 1e-9)
    d = radial @ (in_plane / sin_t)
    r = shift * d + np.sqrt(np.maximum(radius**2 - shift**2 * (1 - d * d), 0.0))
    off = (r - radius) if rim else (radius - r)
    return np.asarray(off <= WALL_TOLERANCE_MM)


def _circles_on(
    plane: Plane, found: _Edges, centre_hint: np.ndarray, intr: Intrinsics, limits: GateLimits
) -> tuple[np.ndarray, Circles, list[np.ndarray]]:
    """Back-project the edges onto ``plane`` and fit the concentric circles; return the centre,
    the circles, and the rays of the points used (rim, hole: where the boundary seen is the top
    face's own edge, ``_hidden_wall``)."""
    rays = [pixel_rays(e[:, 0], e[:, 1], intr) for e in (found.rim, found.hole)]
    rim, hole = plane.intersect(rays[0]), plane.intersect(rays[1])
    hint = plane.intersect(centre_hint[None, :] / centre_hint[2])[0]
    keep_rim = _hidden_wall(rim, hint, plane.normal, RING.outer_radius_mm, rim=True)
    keep_hole = _hidden_wall(hole, hint, plane.normal, RING.hole_radius_mm, rim=False)
    if min(keep_rim.sum(), keep_hole.sum()) < limits.min_edge_points:
        raise _Reject(
            f"too few usable gray edge points (rim {keep_rim.sum()}, hole {keep_hole.sum()})"
        )
    e1, e2 = plane_basis(plane.normal)
    sets = [
        np.column_stack([(p - hint) @ e1, (p - hint) @ e2])
        for p in (rim[keep_rim], hole[keep_hole])
    ]
    circles = _fillet_corrected(sets, _fillet_shifts(sets, hint, plane.normal, e1, e2, found))
    centre = hint + circles.centre[0] * e1 + circles.centre[1] * e2
    return centre, circles, [rays[0][keep_rim], rays[1][keep_hole]]


def _fillet_shifts(
    sets: list[np.ndarray],
    hint: np.ndarray,
    normal: np.ndarray,
    e1: np.ndarray,
    e2: np.ndarray,
    found: _Edges,
) -> list[np.ndarray]:
    """Per edge point (plane coordinates around ``hint``, rim then hole), the rounded edge's
    radial shift of the step seen, mm per mm of fillet (fillet.point_shifts)."""
    cos_t, sin_t, in_plane = _view(hint, normal)
    tau = np.array([in_plane @ e1, in_plane @ e2]) / max(sin_t, 1e-9)
    tan_t = sin_t / max(cos_t, 1e-6)
    return [
        fillet.point_shifts(pts, tau, tan_t, dark, rim)
        for pts, dark, rim in ((sets[0], found.rim_dark, True), (sets[1], found.hole_dark, False))
    ]


def _fillet_corrected(sets: list[np.ndarray], shifts: list[np.ndarray]) -> Circles:
    """The concentric circles through the edge points (plane coordinates around the centre's
    hint, rim then hole) with the rounded edges' shift (``_fillet_shifts``) undone for the
    middle of the ring's fillet range; the covariance carries the range's spread and the
    model's error (fillet.py)."""
    mid, sigma = fillet.correction_mm()
    undone = [
        pts - mid * g[:, None] * pts / np.maximum(norms(pts, axis=1, keepdims=True), 1e-9)
        for pts, g in zip(sets, shifts, strict=True)
    ]
    try:
        circles = fit_concentric(undone)
    except ValueError as exc:
        raise _Reject(f"circle fit failed: {exc}") from None
    response = radial_response(undone, circles, shifts)
    return replace(circles, cov=circles.cov + sigma**2 * np.outer(response, response))


def _cone(
    outline: list[np.ndarray],
    found: _Edges,
    pivot: np.ndarray,
    normal: np.ndarray,
    tilt_cov: np.ndarray,
    tilt_basis: tuple[np.ndarray, np.ndarray],
) -> Cone | None:
    """The outline's own plane (cone.py) about ``pivot``, the depth's ``normal`` and its tilt
    covariance (about ``tilt_basis``) the prior; the fillet corrected as in ``_circles_on``."""
    e1, e2 = plane_basis(normal)
    plane = Plane(normal, -float(normal @ pivot), 0.0, 0)
    sets = []
    for rays in outline:
        p = plane.intersect(rays) - pivot
        sets.append(np.column_stack([p @ e1, p @ e2]))
    shifts = _fillet_shifts(sets, pivot, normal, e1, e2, found)
    mid, _ = fillet.correction_mm()
    return fit_cone(outline, [-mid * g for g in shifts], pivot, normal, tilt_cov, tilt_basis)


def _radial(pts: np.ndarray, plane: Plane, centre: np.ndarray) -> np.ndarray:
    """Distance of each point from the axis through ``centre`` along the plane's normal."""
    return axis_distance(pts, plane.normal, centre)


def _height(
    plane: Plane, floor: np.ndarray, pts: np.ndarray, centre: np.ndarray, limits: GateLimits
) -> tuple[float, str, int]:
    """Height of the top plane above the skin: through the hole, else just outside the ring."""
    source = "hole"
    if len(floor) < limits.min_floor_points:
        radial = _radial(pts, plane, centre)
        h = plane.signed_distance(pts)
        band = (radial > SKIN_BAND_MM[0]) & (radial < SKIN_BAND_MM[1])
        floor = pts[band & (np.abs(h) < 2 * RING.height_mm + 2.0)]
        source = "skin"
    if len(floor) < limits.min_floor_points:
        raise _Reject(
            f"too few depth points on the skin, through the hole or around the ring "
            f"({len(floor)} < {limits.min_floor_points})"
        )
    return -robust_mean(plane.signed_distance(floor)), source, len(floor)


def _first_plane(
    blob: Blob,
    pts: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    hint: np.ndarray,
    limits: GateLimits,
    lowest_mm: float | None = None,
) -> Plane:
    """Plane and height from the pixels the blob's ellipses put on the top face and the floor;
    the height must lie within FIRST_HEIGHT_MM, or above ``lowest_mm`` where that is given."""
    assert blob.hole is not None
    top = _inside(blob.outer, u, v, EDGE_MARGIN_PX) & _outside(blob.hole, u, v, EDGE_MARGIN_PX)
    if top.sum() < limits.min_top_points:
        raise _TooFewTopPoints(top, limits)
    plane = fit_plane(pts[top])
    centre = plane.intersect(hint[None, :])[0]
    height, _, _ = _height(plane, pts[_inside(blob.hole, u, v, 1.5)], pts, centre, limits)
    low = FIRST_HEIGHT_MM[0] if lowest_mm is None else lowest_mm
    if not low <= height <= FIRST_HEIGHT_MM[1]:
        raise _Reject(check_height(height, limits) or f"height {height:.2f} mm")
    return plane


# Depth points of the top-face band count when within this far of the first plane: at least
# TOP_WINDOW_MM, wider where the depth is noisier. A window narrower than the noise truncates it,
# so the plane's residuals understate the noise and the refit stays tied to the first plane's
# error: at 400P with its noise at x1, a ring's normal scattered 2.3-2.9 degrees over frames
# against 1.3 stated, with a fixed 1.5 mm window.
TOP_WINDOW_MM = 1.5
TOP_WINDOW_SIGMAS = 3.0


def _top_window_mm(h: np.ndarray) -> float:
    """How far from the first plane a top-face point may lie (mm), from the band's own spread."""
    if len(h) == 0:
        return TOP_WINDOW_MM
    return max(TOP_WINDOW_MM, TOP_WINDOW_SIGMAS * mad_scale(h))


def _reselect(
    pts: np.ndarray, plane: Plane, centre: np.ndarray, limits: GateLimits
) -> tuple[Plane, np.ndarray, np.ndarray]:
    """Refit the plane on the top-face band around ``centre``; return it, the floor, the top."""
    h = plane.signed_distance(pts)
    radial = _radial(pts, plane, centre)
    band = (radial > TOP_BAND_MM[0]) & (radial < TOP_BAND_MM[1])
    top = band & (np.abs(h) < _top_window_mm(h[band]))
    if top.sum() < limits.min_top_points:
        raise _TooFewTopPoints(top, limits)
    floor = (radial < FLOOR_RADIUS_MM) & (np.abs(h) < 2 * RING.height_mm + 2.0)
    return fit_plane(pts[top]), pts[floor], top


def refine_ring(
    gray: np.ndarray,
    blob: Blob,
    u: np.ndarray,
    v: np.ndarray,
    z: np.ndarray,
    intr: Intrinsics,
    speckle: bool,
    limits: GateLimits,
    lap: Lap,
    motion_px: tuple[float, float] = (0.0, 0.0),
    grid: DisparityGrid | None = None,
    pair: PairCrops | None = None,
) -> RingPose | Rejection:
    """Locate one ring from its blob and masked depth (pixels u, v with depth z in mm).

    ``motion_px`` is the ring's image shift from the gray image to the one after the depth step
    (zero where there is none); ``grid`` says which depths the matcher can deliver
    (QualityMode.disparity_grid; None where not known); ``pair`` is the IR pair's windows
    around the ring, where the frame has a pair: the top plane and the height are then measured
    on it (pair.py)."""
    if blob.hole is None:
        return Rejection("no hole in the blob", blob.roi)
    motion = np.asarray(motion_px)
    try:
        return _refine(gray, blob, u, v, z, intr, speckle, limits, lap, motion, grid, pair)
    except _TooFewTopPoints as why:
        return Rejection(_beyond_search(str(why), blob, intr, grid), blob.roi)
    except _Reject as why:
        return Rejection(str(why), blob.roi)


# The outline's size puts a ring's distance within about this factor: the blob's threshold
# moves its contour by a pixel or two on a 30-40 px radius (rings at 320 mm read 335-347 mm).
SIZE_RANGE = 1.1


def _beyond_search(reason: str, blob: Blob, intr: Intrinsics, grid: DisparityGrid | None) -> str:
    """``reason`` (too few depth points), and why, where the ring is nearer than the stereo search
    reaches (DisparityGrid.nearest_mm): its distance from its size in the gray image (the
    outline's major semi-axis, which a tilt does not shorten), so an integrator reads that the
    mode or the working distance is wrong, not the ring."""
    if grid is None or grid.nearest_mm <= 0:
        return reason
    z_mm = intr.fx * RING.outer_radius_mm / max(blob.outer.a, blob.outer.b, 1.0)
    if z_mm >= SIZE_RANGE * grid.nearest_mm:
        return reason
    return (
        f"{reason}: this mode's stereo matching finds nothing nearer than "
        f"{grid.nearest_mm:.0f} mm, and by its size the ring is about {z_mm:.0f} mm away "
        "(400P modes reach nearer)"
    )


def _refine(
    gray: np.ndarray,
    blob: Blob,
    u: np.ndarray,
    v: np.ndarray,
    z: np.ndarray,
    intr: Intrinsics,
    speckle: bool,
    limits: GateLimits,
    lap: Lap,
    motion: np.ndarray,
    grid: DisparityGrid | None,
    pair: PairCrops | None,
) -> RingPose:
    pts = back_project(u, v, z, intr)
    lap("cloud")
    hint = np.array([(blob.outer.cx - intr.cx) / intr.fx, (blob.outer.cy - intr.cy) / intr.fy, 1.0])
    # A matcher pulls the hole's floor toward the face (pair.py), as far as flattening the ring
    # in 400P: where the pair will measure the height, the first check leaves it to the pair.
    first = _first_plane(blob, pts, u, v, hint, limits, -np.inf if pair is not None else None)
    found = _find_edges(gray, blob, speckle)
    # Half-way through the bracket: where the ring was, on average, while depth was taken.
    found = replace(found, rim=found.rim + motion / 2, hole=found.hole + motion / 2)
    centre, _, _ = _circles_on(first, found, hint, intr, limits)
    u, v, pts, shift = _coregistered(u, v, z, pts, first, centre, intr)
    plane, floor, top_mask = _reselect(pts, first, centre, limits)
    top_points = int(top_mask.sum())
    # One basis for the plane's circles, its tilt covariance, the cone's prior and the pose.
    basis = plane_basis(plane.normal)
    measured = (
        top_from_pair(pair, plane, centre, found.blur_px, basis, intr) if pair is not None else None
    )
    _check_flat(plane, limits)
    offset_var, tilt_cov, rounding, bias = _plane_cov(pts, u, v, top_mask, plane, basis, intr, grid)
    depth_height = _depth_height(plane, floor, pts, centre, limits, intr, offset_var, rounding[0])
    height = _checked_height(depth_height, measured, limits)
    # The depth's plane and the pair's are two measurements of one face; each of its offset and
    # its tilt is taken from the one that states it the more precisely (_better_top).
    best = _better_top(plane, offset_var, tilt_cov, measured, centre)
    on = best.plane
    top_fit, circles, outline = _circles_on(on, found, centre, intr, limits)
    lap("fit")
    reg = register(pts, pose_matrix(top_fit - RING.height_mm * on.normal, on.normal, basis[0]))
    icp_normal = reg.pose[:3, 2]
    top_icp = reg.pose[:3, 3] + RING.height_mm * icp_normal
    # The lateral centre comes from the gray edges and ICP contributes the plane it lies on
    # (or the pair does, where it measured the offset or the tilt the better); the cone fit then
    # refines where on that plane the centre is and how the plane is tilted.
    ray = top_fit / np.linalg.norm(top_fit)
    lap("register")
    depth_normal = best.plane.normal if best.tilt_from == "pair" else icp_normal
    through = best.plane.intersect(ray[None, :])[0] if best.offset_from == "pair" else top_icp
    pivot = ray * float((depth_normal @ through) / (depth_normal @ ray))
    offset_var, tilt_cov = best.offset_var, best.tilt_cov
    if best.offset_from == "pair":  # measured on the images: no matcher's disparity, bias or steps
        rounding, bias = (0.0, rounding[1]), 0.0
    cone = _cone(outline, found, pivot, depth_normal, tilt_cov, basis)
    lap("fit")  # the cone is stage 5 too (the paper's cone and circle fitting)
    # The covariance stays the one of the circles on the depth's plane and of the depth's tilt:
    # measured on the bench, it holds the cone's estimate (cone.py says why the cone's own
    # covariance does not).
    top, normal = (pivot, depth_normal) if cone is None else (cone.centre, cone.normal)
    entry = top - RING.height_mm * normal
    cov = _entry_cov(top, normal, basis, circles.cov[:2, :2], offset_var, tilt_cov, intr, shift.cov)
    cov = cov + motion_covariance(top, normal, motion, intr)
    radii = _unblurred_radii(circles, found.blur_px, float(top[2]), intr)
    quality = Quality(
        method="refined",
        points=reg.points,
        top_points=top_points,
        floor_points=height.points,
        height_from=height.source,
        fit_rms_mm=plane.rms_mm,
        edge_rms_mm=circles.rms_mm,
        outer_radius_mm=radii[0],
        hole_radius_mm=radii[1],
        blur_px=found.blur_px,
        r95_mm=r95(cov),
        height_mm=height.mm,
        height_sd_mm=round(height.sd_mm or 0.0, 4),
        icp_fitness=reg.fitness,
        icp_rmse_mm=reg.rmse_mm,
        # ICP may slide along the annulus (reported), but must agree on the height.
        icp_shift_mm=float(abs(icp_normal @ (top_icp - top_fit))),
        icp_slide_mm=float(np.linalg.norm(top_icp - top_fit)),
        motion_px=float(np.hypot(*motion)),
        depth_rounding_mm=rounding[0],
        depth_step_mm=rounding[1],
        matching_bias_mm=bias,
        pair_rows_px=round(measured.rows_px, 3) if measured is not None else 0.0,
        offset_from=best.offset_from,
        tilt_from=best.tilt_from,
    )
    radius_sd = float(np.sqrt(max(circles.cov[2, 2], circles.cov[3, 3])))
    reason = _gate(quality, normal, top, radius_sd, intr, limits)
    lap("gate")
    if reason is not None:
        raise _Reject(reason)
    return _pose(entry, normal, top, quality, cov, blob.roi)


@dataclass(frozen=True)
class _Top:
    """The top plane a pose is built on, its offset's variance along the normal (mm^2) and its
    tilt's covariance (rad^2), and which measurement ("depth" or "pair") gave each."""

    plane: Plane
    offset_var: float
    tilt_cov: np.ndarray
    offset_from: str
    tilt_from: str


def _better_top(
    depth: Plane,
    depth_offset_var: float,
    depth_tilt_cov: np.ndarray,
    measured: PairPlane | None,
    centre: np.ndarray,
) -> _Top:
    """The top plane from the depth's and the IR pair's measurements of the face: its offset (at
    ``centre``'s ray) from the one with the smaller stated variance, its tilt from the one whose
    stated tilt moves the entry point the less (the smaller trace; both are about one basis).

    Neither always wins. The pair's fit measures the face without the matcher's windows and
    bias, but only on the face's own few dots: on the simulator's pair, beyond about 500 mm or
    on the 400P grid, its offset and its tilt were 3-8 times less certain than the averaged
    depth's, and taking it whole refused 9 of 23 rings the depth placed within 0.5 mm. A device
    states its matcher's bias in the depth's offset (Intrinsics.matching_bias_px: 0.24 mm at
    400 mm, 0.55 mm at 600 mm for 0.1 px), so there the pair's offset wins more often. On a
    device both come from one exposure's images, so they are not combined as if independent:
    each part is the better one's alone, which states no more than that one measured."""
    depth_top = _Top(depth, depth_offset_var, depth_tilt_cov, "depth", "depth")
    if measured is None:
        return depth_top
    pair_offset = measured.offset_var < depth_offset_var
    pair_tilt = float(np.trace(measured.tilt_cov)) < float(np.trace(depth_tilt_cov))
    if not (pair_offset or pair_tilt):
        return depth_top
    if pair_offset and pair_tilt:
        return _Top(measured.plane, measured.offset_var, measured.tilt_cov, "pair", "pair")
    ray = centre / np.linalg.norm(centre)
    normal = measured.plane.normal if pair_tilt else depth.normal
    at = (measured.plane if pair_offset else depth).intersect(ray[None, :])[0]
    return _Top(
        Plane(normal, -float(normal @ at), depth.rms_mm, depth.inliers),
        measured.offset_var if pair_offset else depth_offset_var,
        measured.tilt_cov if pair_tilt else depth_tilt_cov,
        "pair" if pair_offset else "depth",
        "pair" if pair_tilt else "depth",
    )


def _check_flat(plane: Plane, limits: GateLimits) -> None:
    """Refuse a reselected top face that is not flat."""
    if plane.rms_mm > limits.max_plane_rms_mm:
        raise _Reject(
            f"top face not flat: plane rms {plane.rms_mm:.2f} mm > {limits.max_plane_rms_mm:.2f}"
        )


def _depth_height(
    plane: Plane,
    floor: np.ndarray,
    pts: np.ndarray,
    centre: np.ndarray,
    limits: GateLimits,
    intr: Intrinsics,
    face_var: float,
    rounding_sd: float,
) -> Height:
    """The depth's height (_height), with a sigma where it was measured through the hole on a
    depth no matcher made (height.py says why only there); ``face_var`` and ``rounding_sd`` are
    the face's offset variance and rounding sigma (_plane_cov)."""
    value, source, points = _height(plane, floor, pts, centre, limits)
    sd = None
    if source == "hole" and intr.matching_bias_px == 0.0:
        sd = hole_sd(plane, floor, intr, face_var, rounding_sd)
    return Height(value, sd, source, points)


def _checked_height(depth: Height, measured: PairPlane | None, limits: GateLimits) -> Height:
    """The height that decides the height check (height.decide) of the depth's and the pair's,
    where it measured one; refused where it fails."""
    decided, reason = decide(depth, measured.height if measured is not None else None, limits)
    if reason:
        raise _Reject(reason)
    return decided


def _pose(
    entry: np.ndarray,
    normal: np.ndarray,
    top: np.ndarray,
    quality: Quality,
    cov: np.ndarray,
    roi: tuple[int, int, int, int],
) -> RingPose:
    """The published pose, rounded where the wire format rounds it."""
    cov_mm2 = tuple(tuple(round(float(c), 6) for c in row) for row in cov)
    return RingPose(
        _vec(entry),
        _vec(normal),
        _vec(top),
        _rounded(asdict(quality)),
        roi,
        cov_mm2=cov_mm2,  # type: ignore[arg-type]
        r95_mm=round(quality.r95_mm, 4),
    )


def _coregistered(
    u: np.ndarray,
    v: np.ndarray,
    z: np.ndarray,
    pts: np.ndarray,
    first: Plane,
    centre: np.ndarray,
    intr: Intrinsics,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, Shift]:
    """The depth map's registration to the gray grid, measured on this ring's walls (the stated
    registration is the prior): the depth pixels moved to where the gray grid puts them, their
    points, and the shift with its covariance."""
    shift = estimate_shift(
        u, v, first.signed_distance(pts), centre, first.normal, intr, intr.registration_px
    )
    if not shift.pixels:
        return u, v, pts, shift
    u, v = u + shift.d[0], v + shift.d[1]
    return u, v, back_project(u, v, z, intr), shift


def _plane_cov(
    pts: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    top_mask: np.ndarray,
    plane: Plane,
    basis: tuple[np.ndarray, np.ndarray],
    intr: Intrinsics,
    grid: DisparityGrid | None,
) -> tuple[float, np.ndarray, tuple[float, float], float]:
    """The top plane's offset variance (mm^2, with the depth's rounding and the matcher's bias)
    and tilt covariance (rad^2, about ``basis``, its plane_basis) from this ROI's own residuals;
    the rounding's own sigma along the normal with the step it is of, and the matcher's bias
    along it (mm; uncertainty.py)."""
    e1, e2 = basis
    res = plane.signed_distance(pts[top_mask])
    inl = np.abs(res) < 3.0 * max(plane.rms_mm, 0.3)  # the plane fit's Tukey weights drop the rest
    top = pts[top_mask][inl]
    inflation = depth_inflation(u[top_mask][inl], v[top_mask][inl], res[inl])
    offset_var, tilt_cov = plane_covariance(top, res[inl], e1, e2, inflation)
    # The depth is rounded along z: a depth error b moves a point along its ray by b / ray_z,
    # and the plane by that along its normal.
    rays = top / top[:, 2:3]
    on_plane = plane.intersect(rays)
    z_rms = float(np.sqrt(np.mean((top[:, 2] - on_plane[:, 2]) ** 2)))
    q = on_plane - on_plane.mean(axis=0)
    xy, step = np.column_stack([q @ e1, q @ e2]), intr.mm_per_unit()
    noise = noise_before_rounding(top[:, 2], xy, step, z_rms, inflation)
    r_offset, r_tilt = rounding_covariance(on_plane[:, 2], xy, step, noise)
    # One frame's depth is stepped by the matcher's disparity grid too (coarser than 1/8 mm in
    # the unaveraged modes); where it is, that states the staircase and the unit's term adds.
    z_mean = float(np.mean(on_plane[:, 2]))
    scale = grid.scale_at(z_mean) if grid is not None else 0.0
    d_offset, d_tilt, d_step = disparity_rounding(
        top[:, 2], on_plane[:, 2], xy, scale, step, inflation
    )
    r_offset, r_tilt = r_offset + d_offset, r_tilt + d_tilt
    gain = abs(float(plane.normal @ rays.mean(axis=0)))
    rounding = (float(gain * np.sqrt(r_offset)), max(step, d_step))
    # The matcher's systematic error on this face (Intrinsics.matching_bias_px): one disparity
    # error shared by the whole face, so it moves the plane's offset and no residual shows it.
    z_bias = intr.matching_bias_px * (grid.depth_per_px(z_mean) if grid is not None else 0.0)
    offset = offset_var + gain**2 * (r_offset + z_bias**2)
    return offset, tilt_cov + gain**2 * r_tilt, rounding, float(gain * z_bias)


def _entry_cov(
    top: np.ndarray,
    normal: np.ndarray,
    basis: tuple[np.ndarray, np.ndarray],
    lateral_cov: np.ndarray,
    offset_var: float,
    tilt_cov: np.ndarray,
    intr: Intrinsics,
    shift_cov: np.ndarray,
) -> np.ndarray:
    """The entry point's covariance (uncertainty.py) from its in-plane part, the plane's offset
    and tilt, and the depth's registration."""
    # Only the registration error along the image direction in which the plane's depth changes
    # moves the plane along the line of sight.
    tilt_dir = normal[:2] / max(float(np.linalg.norm(normal[:2])), 1e-9)
    reg_px = float(np.sqrt(max(tilt_dir @ shift_cov @ tilt_dir, 0.0)))
    return entry_covariance(
        top, normal, basis[0], basis[1], lateral_cov, offset_var, tilt_cov, intr.fx, reg_px
    )


def _unblurred_radii(
    circles: Circles, blur_px: float, z_mm: float, intr: Intrinsics
) -> tuple[float, float]:
    """The rim and hole radii (mm) with the blur's inward pull on the edges undone."""
    px_per_mm = intr.fx / z_mm
    seen = (circles.radii[0] * px_per_mm, circles.radii[1] * px_per_mm)
    (rim, hole), _ = edges.unblur_radii(seen, blur_px)
    return rim / px_per_mm, hole / px_per_mm


def _gate(
    q: Quality,
    normal: np.ndarray,
    top: np.ndarray,
    radius_sd_mm: float,
    intr: Intrinsics,
    limits: GateLimits,
) -> str | None:
    if q.r95_mm > limits.max_r95_mm:
        moved = f", moved {q.motion_px:.1f} px during the depth step" if q.motion_px >= 0.1 else ""
        unit = intr.mm_per_unit()
        steps = (
            f"rounded to {unit:g} mm"
            if q.depth_step_mm <= unit
            else f"in disparity steps of {q.depth_step_mm:.2f} mm"
        )
        rounding = q.depth_rounding_mm
        rounded = f", depth {steps}: {rounding:.2f} mm" if rounding >= 0.05 else ""
        bias = q.matching_bias_mm
        biased = f", matcher's bias {bias:.2f} mm" if bias >= 0.05 else ""
        return (
            f"uncertain: r95 {q.r95_mm:.2f} mm > {limits.max_r95_mm:.2f} "
            f"(edges rms {q.edge_rms_mm:.3f} mm, top rms {q.fit_rms_mm:.2f} mm"
            f"{moved}{rounded}{biased})"
        )
    reason = check_radii(
        q.outer_radius_mm, q.hole_radius_mm, radius_sd_mm, float(top[2]) / intr.fx, limits
    )
    if reason:
        return reason
    tilt = float(np.degrees(np.arccos(np.clip(-normal @ top / np.linalg.norm(top), -1, 1))))
    if tilt > limits.max_tilt_deg:
        return f"tilted {tilt:.0f} deg from the line of sight > {limits.max_tilt_deg:.0f}"
    return check_registration(q.icp_fitness, q.icp_rmse_mm, q.fit_rms_mm, q.icp_shift_mm, limits)


def _vec(a: np.ndarray) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))


def _rounded(d: dict[str, object]) -> dict[str, object]:
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in d.items()}
