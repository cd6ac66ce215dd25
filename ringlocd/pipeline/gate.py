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
    # The pose's own 95 % radius (uncertainty.py): the navigation's needle-entry budget is 1 mm,
    # and half of it is left to the planning and the needle.
    max_r95_mm: float = 0.5
    # Radii: a rounded top edge (fillet up to 0.5 mm) moves the seen rim in and the hole out by up
    # to its radius; the blur model leaves up to ~0.2 px (edges.unblur_radii); plus 3 sigma of
    # the fit. A sticker has the right radii anyway: the height tells it apart.
    radius_allowance_mm: float = 0.5
    radius_model_px: float = 0.2
    height_tolerance_mm: float = 1.0  # 400P smooths the hole floor up by ~0.3 mm; noise adds
    # A height with a stated sigma (the IR pair's, or the depth model's through the hole:
    # pipeline/height.py) must also lie this many sigma above the thickest flat look-alike
    # guarded against: a sticker is 0.2 mm (geometry.STICKER_THICKNESS_MM), 0.5 leaves room for
    # thicker labels and tape. One-sided, 4 sigma lets a flat one through about once in 30 000
    # frames, and only where its radii also pass. The old rule, sigma at most 1/3 mm and the
    # 1 mm tolerance, implied the same 4 sigma for look-alikes up to 0.67 mm, but refused every
    # ring whose hole showed the pair too few pixels for 1/3 mm (most rings at 500-600 mm in
    # stereo=matched).
    flat_lookalike_mm: float = 0.5
    flat_sigmas: float = 4.0
    max_tilt_deg: float = 65.0
    min_icp_fitness: float = 0.6
    max_icp_rmse_ratio: float = 2.5  # ICP rmse over the top plane rms: both are mostly noise
    max_icp_shift_mm: float = 0.5
    duplicate_mm: float = 8.0  # two poses closer than this are one ring


def check_radii(
    outer_mm: float, hole_mm: float, sd_mm: float, mm_per_px: float, limits: GateLimits
) -> str | None:
    """A reason if the fitted rim or hole radius is not the ring's, within what the fillet, the
    blur model and the fit's own ``sd_mm`` allow."""
    tol = limits.radius_allowance_mm + limits.radius_model_px * mm_per_px + 3.0 * sd_mm
    if abs(outer_mm - RING.outer_radius_mm) > tol:
        return f"outer radius {outer_mm:.2f} mm, expected {RING.outer_radius_mm:.1f} ± {tol:.2f}"
    if abs(hole_mm - RING.hole_radius_mm) > tol:
        return f"hole radius {hole_mm:.2f} mm, expected {RING.hole_radius_mm:.1f} ± {tol:.2f}"
    return None


def check_height(height_mm: float, limits: GateLimits, sd_mm: float | None = None) -> str | None:
    """A reason if the top face is not the ring's height above the skin seen through the hole;
    where the height states its sigma ``sd_mm``, also if it does not lie ``flat_sigmas`` of it
    above a flat look-alike."""
    tol = limits.height_tolerance_mm
    # Written as "not within" so that a NaN height (no comparison holds) is refused, not passed.
    if not abs(height_mm - RING.height_mm) <= tol:
        return (
            f"height {height_mm:.2f} mm from skin to top face, "
            f"expected {RING.height_mm:.1f} ± {tol:.1f}"
        )
    if sd_mm is not None and not height_mm >= _flat_bound(sd_mm, limits):
        return (
            f"height {height_mm:.2f} ± {sd_mm:.2f} mm from skin to top face, not "
            f"{limits.flat_sigmas:.0f} sigma above a flat look-alike "
            f"({limits.flat_lookalike_mm:.1f} mm): needs {_flat_bound(sd_mm, limits):.2f}"
        )
    return None


def height_decides(sd_mm: float, limits: GateLimits) -> bool:
    """Whether a height measured to ``sd_mm`` can pass check_height for a ring at its nominal
    height: beyond that sigma even a perfect ring could not be told from a flat look-alike."""
    return _flat_bound(sd_mm, limits) <= RING.height_mm


def _flat_bound(sd_mm: float, limits: GateLimits) -> float:
    return limits.flat_lookalike_mm + limits.flat_sigmas * sd_mm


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
