"""Each pose's own uncertainty: the entry point's 3x3 covariance (mm^2) and its 95 % radius.

The entry point is built from three measured things, and its covariance adds their parts:

1. **The lateral centre**, from the gray edges fitted with concentric circles on the top plane
   (fit.py gives its 2x2 covariance from the edge residuals, inflated for their correlation along
   the contour), plus the rounded edges' part: the fit undoes their shift for the middle of the
   ring's fillet range, and the rest of the range moves the centre toward or away from the camera
   (fillet.py; refine._fillet_corrected adds it to the circles' covariance).
2. **The top plane**, from the depth on the top face: its offset moves the centre along the line
   of sight, and its tilt moves the entry point, 3 mm below the top, sideways. Both follow from the
   plane residuals, inflated for the correlation of neighbouring depth pixels, which is measured on
   the same residuals (stereo matching windows and 400P binning spread one error over several
   pixels).
3. **What the residuals cannot show**: the registration of depth to gray (a lateral depth error
   of ``Intrinsics.registration_px``, a calibration fact of the camera, moves a tilted plane along
   the line of sight), and the ceramic's height tolerance along the axis.
4. **Motion during the depth step** (motion.py): the ring's shift between the gray images before
   and after it, carried onto the top plane. The pose takes the middle of that bracket. When
   within it the body moved is unknown: a jump just before the depth step leaves the truth at the
   bracket's far end, half the shift away. So the shift's half is the sigma along it, and the 95 %
   radius covers either end.

The pose's centre and normal themselves come from the cone fit (cone.py), which joins the
outline's tilt to the depth's. Its own covariance is too small on hard images, so the pose states
this one, built from the circles on the depth's plane and the depth's tilt, which holds the
cone's estimate on the bench (cone.py says how it was measured).

``r95`` is the radius of the sphere around the estimate that holds the true point with 95 %
probability under that Gaussian, computed from the covariance's eigenvalues on a fixed set of
normal samples, so it is deterministic.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from ringlocd.frames import Intrinsics
from ringlocd.geometry import RING
from ringlocd.pipeline.cloud import pixel_rays

# Height tolerance of the ceramic ring (sigma, mm): +-0.05 mm machined, uniform.
HEIGHT_SIGMA_MM = 0.05 / np.sqrt(3.0)
# The autocorrelation is summed up to its first non-positive lag (Geyer's initial positive
# sequence), and at most this far: farther than any stereo matching window reaches, also on the
# 400P grid, where one matching pixel spans 2x2 output pixels and a 5-7 px window spans 10-14.
_MAX_LAG_PX = 12


def _lag_correlation(img: np.ndarray, axis: int) -> float:
    """1 + 2 * sum of the positive autocorrelations of a residual image along one axis (NaN =
    no sample), up to _MAX_LAG_PX."""
    tau = 1.0
    if axis == 1:
        img = img.T
    for lag in range(1, min(_MAX_LAG_PX, img.shape[0] - 1) + 1):
        a, b = img[lag:], img[:-lag]
        ok = np.isfinite(a) & np.isfinite(b)
        if ok.sum() < 20:
            break
        x, y = a[ok], b[ok]
        rho = float(np.mean(x * y) / max(np.sqrt(np.mean(x * x) * np.mean(y * y)), 1e-12))
        if rho <= 0:
            break
        tau += 2.0 * rho
    return tau


def depth_inflation(u: np.ndarray, v: np.ndarray, residuals: np.ndarray) -> float:
    """How many neighbouring depth pixels share one error: the product of the integrated
    autocorrelations of the plane residuals along rows and columns (a separable model)."""
    if len(u) < 20:
        return 1.0
    ui, vi = np.rint(u).astype(int), np.rint(v).astype(int)
    u0, v0 = ui.min(), vi.min()
    img = np.full((vi.max() - v0 + 1, ui.max() - u0 + 1), np.nan)
    img[vi - v0, ui - u0] = residuals - residuals.mean()
    return _lag_correlation(img, 0) * _lag_correlation(img, 1)


def plane_covariance(
    points: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    residuals: np.ndarray,
    e1: np.ndarray,
    e2: np.ndarray,
) -> tuple[float, np.ndarray]:
    """Variance of the plane's offset (mm^2) and 2x2 covariance of its tilt (rad^2, about e1/e2)
    from the top-face points, their pixels and their residuals to the plane."""
    n = len(points)
    if n < 4:
        raise ValueError(f"a plane's uncertainty needs 4 points, got {n}")
    s2 = float(residuals @ residuals) / (n - 3) * depth_inflation(u, v, residuals)
    q = points - points.mean(axis=0)
    qq = np.column_stack([q @ e1, q @ e2])
    return s2 / n, s2 * np.linalg.inv(qq.T @ qq)


def entry_covariance(
    top: np.ndarray,
    normal: np.ndarray,
    e1: np.ndarray,
    e2: np.ndarray,
    centre_cov: np.ndarray,
    offset_var: float,
    tilt_cov: np.ndarray,
    fx: float,
    registration_px: float,
) -> np.ndarray:
    """The entry point's 3x3 covariance (mm^2) from the parts in the module docstring."""
    basis = np.column_stack([e1, e2])  # 3x2, in-plane directions
    ray = top / np.linalg.norm(top)
    cos_t = abs(float(ray @ normal))
    along = ray / max(cos_t, 0.2)  # a plane offset of 1 mm moves the point this far on its ray
    # A lateral depth error of r px shifts the plane's depth by r * z / fx * tan(theta) along the
    # line of sight, i.e. its offset along the normal by r * z / fx * sin(theta); ``along``
    # carries a normal offset back onto the ray.
    sin_t = np.sqrt(max(1.0 - cos_t * cos_t, 0.0))
    reg_mm = registration_px * float(top[2]) / fx * sin_t
    cov = basis @ centre_cov @ basis.T
    cov += RING.height_mm**2 * (basis @ tilt_cov @ basis.T)
    cov += (offset_var + reg_mm**2) * np.outer(along, along)
    cov += HEIGHT_SIGMA_MM**2 * np.outer(normal, normal)
    return np.asarray(0.5 * (cov + cov.T))


def motion_covariance(
    top: np.ndarray, normal: np.ndarray, motion_px: np.ndarray, intr: Intrinsics
) -> np.ndarray:
    """The spread of a ring that moved ``motion_px`` (image shift) around the depth step: the
    shift carried onto the top plane through ``top`` (normal ``normal``); half of it is the
    sigma along it (either end of the bracket may be the truth)."""
    if not np.any(motion_px):
        return np.zeros((3, 3))
    centre = intr.project(top[None, :])[0]
    half = np.asarray(motion_px, dtype=float) / 2
    ends = np.array([centre - half, centre + half])
    rays = pixel_rays(ends[:, 0], ends[:, 1], intr)
    on_plane = rays * ((normal @ top) / (rays @ normal))[:, None]
    d = on_plane[1] - on_plane[0]
    return np.asarray(np.outer(d, d) / 4.0)


@lru_cache(maxsize=1)
def _unit_samples() -> np.ndarray:
    # Fixed squared standard-normal samples: r95 is then a deterministic function of the
    # eigenvalues (percentile accuracy about 0.5 % at this count).
    rng = np.random.default_rng(20261214)
    return np.asarray(rng.standard_normal((20000, 3)) ** 2)


def r95(cov: np.ndarray) -> float:
    """Radius (mm) of the sphere that holds a 3D Gaussian's true point with 95 % probability."""
    lam = np.clip(np.linalg.eigvalsh(cov), 0.0, None)
    return float(np.sqrt(np.percentile(_unit_samples() @ lam, 95.0)))
