"""The refined method for one ROI: fit (stage 5), register (6) and gate (7).

Inputs are the BLOB analysis of the ROI and its masked depth pixels; the output is a RingPose or a
Rejection whose reason names the gate that failed. No clock, camera or global state.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict

import numpy as np

from ringlocd.frames import Intrinsics
from ringlocd.geometry import RING
from ringlocd.pipeline import edges
from ringlocd.pipeline.cloud import back_project, pixel_rays
from ringlocd.pipeline.fit import Plane, fit_concentric, fit_plane, plane_basis, robust_mean
from ringlocd.pipeline.gate import GateLimits, check_height, check_radii, check_registration
from ringlocd.pipeline.mask import Blob, Ellipse
from ringlocd.pipeline.register import pose_matrix, register
from ringlocd.pipeline.types import Quality, Rejection, RingPose

WALL_TOLERANCE_MM = 0.1  # edge points where a wall shows wider than this are left out
EDGE_MARGIN_PX = 2.0  # depth pixels this close to an edge are mixed; keep them out of the fits

Timer = Callable[[str], None]


def _inside(e: Ellipse, u: np.ndarray, v: np.ndarray, margin_px: float) -> np.ndarray:
    return e.level(u, v) < 1.0 - margin_px / max(min(e.a, e.b), 1.0)


def _outside(e: Ellipse, u: np.ndarray, v: np.ndarray, margin_px: float) -> np.ndarray:
    return e.level(u, v) > 1.0 + margin_px / max(min(e.a, e.b), 1.0)


def _visible_wall_filter(
    plane_pts: np.ndarray, centre: np.ndarray, normal: np.ndarray, sign: float
) -> np.ndarray:
    """Keep edge points where the adjacent wall is hidden (or shows narrower than tolerance).

    Seen at a tilt, the outer wall shows on the side facing the camera and the inner wall on the
    opposite side; there the visible white boundary is the wall's skin-side edge, not the top
    face's. ``sign`` is +1 for the rim, -1 for the hole.
    """
    toward = -centre / np.linalg.norm(centre)
    in_plane = toward - normal * (toward @ normal)
    sin_tilt = float(np.linalg.norm(in_plane))
    if sin_tilt * RING.height_mm <= WALL_TOLERANCE_MM:
        return np.ones(len(plane_pts), dtype=bool)
    radial = plane_pts - centre
    radial /= np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-9)
    facing = sign * (radial @ (in_plane / sin_tilt))
    return np.asarray(facing * sin_tilt * RING.height_mm <= WALL_TOLERANCE_MM)


def _edges_on_plane(
    gray: np.ndarray, blob: Blob, plane: Plane, intr: Intrinsics, speckle: bool
) -> tuple[np.ndarray, np.ndarray] | str:
    """Sub-pixel rim and hole edges, back-projected onto the top plane (3D, mm)."""
    assert blob.hole is not None
    patch = edges.prepare(gray, blob.roi, speckle)
    origin = (blob.roi[0], blob.roi[1])
    half_o = max(3.0, 0.2 * min(blob.outer.a, blob.outer.b))
    half_h = max(1.5, min(3.0, 0.4 * min(blob.hole.a, blob.hole.b)))
    rim, _ = edges.edge_points(patch, origin, blob.outer, -1, half_o)
    hole, _ = edges.edge_points(patch, origin, blob.hole, +1, half_h)
    if min(len(rim), len(hole)) < 12:
        return f"too few gray edge points (rim {len(rim)}, hole {len(hole)})"
    return (
        plane.intersect(pixel_rays(rim[:, 0], rim[:, 1], intr)),
        plane.intersect(pixel_rays(hole[:, 0], hole[:, 1], intr)),
    )


def refine_ring(
    gray: np.ndarray,
    blob: Blob,
    u: np.ndarray,
    v: np.ndarray,
    z: np.ndarray,
    intr: Intrinsics,
    speckle: bool,
    limits: GateLimits,
    lap: Timer,
) -> RingPose | Rejection:
    """Locate one ring from its blob and masked depth (pixels u, v with depth z in mm)."""
    reject = lambda reason: Rejection(reason, blob.roi)  # noqa: E731 - one-line helper
    if blob.hole is None:
        return reject("no hole in the blob")
    pts = back_project(u, v, z, intr)
    lap("cloud")
    top_sel = _inside(blob.outer, u, v, EDGE_MARGIN_PX) & _outside(blob.hole, u, v, EDGE_MARGIN_PX)
    floor_sel = _inside(blob.hole, u, v, 1.5)
    if top_sel.sum() < limits.min_top_points:
        return reject(
            f"too few depth points on the top face ({int(top_sel.sum())} < {limits.min_top_points})"
        )
    plane = fit_plane(pts[top_sel])
    if plane.rms_mm > limits.max_plane_rms_mm:
        return reject(
            f"top face not flat: plane rms {plane.rms_mm:.2f} mm > {limits.max_plane_rms_mm:.2f}"
        )
    # The 3D shape decides first: a flat sticker or an electrode must fail here, on geometry.
    floor = pts[floor_sel]
    if len(floor) < limits.min_floor_points:
        return reject(
            f"too few depth points through the hole ({len(floor)} < {limits.min_floor_points})"
        )
    height = -robust_mean(plane.signed_distance(floor))
    reason = check_height(height, limits)
    if reason:
        return reject(reason)
    found = _edges_on_plane(gray, blob, plane, intr, speckle)
    if isinstance(found, str):
        return reject(found)
    rim3, hole3 = found
    centre0 = plane.intersect(
        pixel_rays(np.array([blob.outer.cx]), np.array([blob.outer.cy]), intr)
    )[0]
    e1, e2 = plane_basis(plane.normal)

    def to2d(p: np.ndarray) -> np.ndarray:
        return np.column_stack([(p - centre0) @ e1, (p - centre0) @ e2])

    rim3 = rim3[_visible_wall_filter(rim3, centre0, plane.normal, +1.0)]
    hole3 = hole3[_visible_wall_filter(hole3, centre0, plane.normal, -1.0)]
    if min(len(rim3), len(hole3)) < limits.min_edge_points:
        return reject(f"too few usable gray edge points (rim {len(rim3)}, hole {len(hole3)})")
    try:
        circles = fit_concentric([to2d(rim3), to2d(hole3)])
    except ValueError as exc:
        return reject(f"circle fit failed: {exc}")
    top_fit = centre0 + circles.centre[0] * e1 + circles.centre[1] * e2
    r_outer, r_hole = circles.radii
    lap("fit")
    reg = register(pts, pose_matrix(top_fit - RING.height_mm * plane.normal, plane.normal, e1))
    normal = reg.pose[:3, 2]
    top_icp = reg.pose[:3, 3] + RING.height_mm * normal
    # The lateral centre comes from the gray edges; ICP contributes the plane it lies on.
    ray = top_fit / np.linalg.norm(top_fit)
    top = ray * float((normal @ top_icp) / (normal @ ray))
    entry = top - RING.height_mm * normal
    # ICP may slide along the annulus (reported), but it must agree on the height of the plane.
    shift = float(abs(normal @ (top_icp - top_fit)))
    slide = float(np.linalg.norm(top_icp - top_fit))
    lap("register")
    quality = Quality(
        method="refined",
        points=reg.points,
        top_points=int(top_sel.sum()),
        floor_points=len(floor),
        fit_rms_mm=plane.rms_mm,
        edge_rms_mm=circles.rms_mm,
        outer_radius_mm=r_outer,
        hole_radius_mm=r_hole,
        height_mm=height,
        icp_fitness=reg.fitness,
        icp_rmse_mm=reg.rmse_mm,
        icp_shift_mm=shift,
        icp_slide_mm=slide,
    )
    reason = _gate(quality, normal, top, limits)
    lap("gate")
    if reason is not None:
        return reject(reason)
    return RingPose(_vec(entry), _vec(normal), _vec(top), _rounded(asdict(quality)), blob.roi)


def _gate(q: Quality, normal: np.ndarray, top: np.ndarray, limits: GateLimits) -> str | None:
    if q.edge_rms_mm > limits.max_edge_rms_mm:
        return f"edges off the circles: rms {q.edge_rms_mm:.3f} mm > {limits.max_edge_rms_mm}"
    reason = check_radii(q.outer_radius_mm, q.hole_radius_mm, limits)
    if reason:
        return reason
    tilt = float(np.degrees(np.arccos(np.clip(-normal @ top / np.linalg.norm(top), -1, 1))))
    if tilt > limits.max_tilt_deg:
        return f"tilted {tilt:.0f} deg from the line of sight > {limits.max_tilt_deg:.0f}"
    return check_registration(q.icp_fitness, q.icp_rmse_mm, q.icp_shift_mm, limits)


def _vec(a: np.ndarray) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))


def _rounded(d: dict[str, object]) -> dict[str, object]:
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in d.items()}
