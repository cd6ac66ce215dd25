"""Stage 7, gate: refuse rather than publish an unsound pose. Every refusal says why.

The limits are physical: the CAD ring is 24/10/3 mm, so its measured radii and height must come out
close to 12, 5 and 3 mm; a flat sticker with a hole has the right radii but no height, an ECG
electrode has no hole and the wrong radius. Residual limits are a few times the noise the camera
produces on a good ring, so a ring that fits worse than that is not trusted.
"""

from __future__ import annotations

from dataclasses import dataclass

from ringlocd.geometry import RING


@dataclass(frozen=True)
class GateLimits:
    """Thresholds of every gate (mm, degrees, counts)."""

    min_top_points: int = 40
    min_floor_points: int = 6
    min_edge_points: int = 24
    max_plane_rms_mm: float = 2.0  # a gross check: noisy modes reach 1 mm on a good ring
    max_edge_rms_px: float = 0.5
    radius_tolerance_mm: float = 0.6
    height_tolerance_mm: float = 1.0  # 400P smooths the hole floor up by ~0.3 mm; noise adds
    max_tilt_deg: float = 65.0
    min_icp_fitness: float = 0.6
    max_icp_rmse_ratio: float = 2.5  # ICP rmse over the top plane rms: both are mostly noise
    max_icp_shift_mm: float = 0.5
    duplicate_mm: float = 8.0  # two poses closer than this are one ring


def check_radii(outer_mm: float, hole_mm: float, limits: GateLimits) -> str | None:
    """A reason if the fitted rim or hole radius is not the ring's."""
    tol = limits.radius_tolerance_mm
    if abs(outer_mm - RING.outer_radius_mm) > tol:
        return f"outer radius {outer_mm:.2f} mm, expected {RING.outer_radius_mm:.1f} ± {tol:.1f}"
    if abs(hole_mm - RING.hole_radius_mm) > tol:
        return f"hole radius {hole_mm:.2f} mm, expected {RING.hole_radius_mm:.1f} ± {tol:.1f}"
    return None


def check_height(height_mm: float, limits: GateLimits) -> str | None:
    """A reason if the top face is not the ring's height above the skin seen through the hole."""
    tol = limits.height_tolerance_mm
    if abs(height_mm - RING.height_mm) > tol:
        return (
            f"height {height_mm:.2f} mm from skin to top face, "
            f"expected {RING.height_mm:.1f} ± {tol:.1f}"
        )
    return None


def check_registration(
    fitness: float, rmse_mm: float, plane_rms_mm: float, shift_mm: float, limits: GateLimits
) -> str | None:
    """A reason if ICP against the template fits badly or disagrees with the geometric fit.

    Depth noise differs by mode and distance, so ICP's rmse is judged against the noise the same
    frame shows on the ring's flat top face.
    """
    if fitness < limits.min_icp_fitness:
        return f"ICP fitness {fitness:.2f} < {limits.min_icp_fitness:.2f}"
    limit = max(1.2, limits.max_icp_rmse_ratio * plane_rms_mm)
    if rmse_mm > limit:
        return f"ICP rmse {rmse_mm:.2f} mm > {limit:.2f} ({limits.max_icp_rmse_ratio} x top rms)"
    if shift_mm > limits.max_icp_shift_mm:
        return f"ICP moved the top plane {shift_mm:.2f} mm > {limits.max_icp_shift_mm:.2f}"
    return None
