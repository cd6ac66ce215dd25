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
   the line of sight), the ceramic's height tolerance along the axis, and the rounding of the
   depth to its unit (``rounding_covariance``): a face seen straight on lies at one depth, and when
   the noise is small against the unit its samples all round the same way, so their mean is off
   by up to half a unit, and a face spanning under a unit becomes a staircase that tilts the
   plane; no residual shows either. How much noise there was before rounding, which smooths
   both away, is read from how the rounded samples mix (``noise_before_rounding``). One frame's
   depth is stepped by the matcher too, on its sub-pixel disparity grid, and those steps are
   coarser than the unit in the unaveraged modes (``disparity_rounding``).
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
# Harmonics of the rounding's sawtooth summed one by one (the noise damps the higher ones; the
# rest, 1.9 % of the sawtooth's variance without noise, is added to the offset as a bound).
_ROUNDING_HARMONICS = 32
# The noise before rounding, from the rounded samples (noise_before_rounding). From 0.6 steps up
# the sawtooth is damped below 0.1 % of the step, so the histogram can add nothing there.
_UNDAMPED_NOISE = 0.6
_NOISE_GRID = np.geomspace(1.5, 0.02, 24)  # noise sigmas tried, in steps, wide to narrow
_PROFILE_DROP = 1.92  # a profile likelihood's 95 % interval: half of chi-square's, 1 dof
_NEWTON_STEPS = 20
_LOG_PHI0 = -0.5 * np.log(2.0 * np.pi)  # log of the standard normal density at 0
# Numerical Recipes' Chebyshev fit erfc(z) = t exp(-z^2 + c0 + c1 t + ... + c9 t^9), with
# t = 1 / (1 + z / 2): c0 to c9.
_ERFC_FIT = (
    -1.26551223,
    1.00002368,
    0.37409196,
    0.09678418,
    -0.18628806,
    0.27886807,
    -1.13520398,
    1.48851587,
    -0.82215223,
    0.17087277,
)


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
    points: np.ndarray, residuals: np.ndarray, e1: np.ndarray, e2: np.ndarray, inflation: float
) -> tuple[float, np.ndarray]:
    """Variance of the plane's offset (mm^2) and 2x2 covariance of its tilt (rad^2, about e1/e2)
    from the top-face points, their residuals to the plane and how many neighbouring pixels
    share one error (``depth_inflation`` of the same residuals)."""
    n = len(points)
    if n < 4:
        raise ValueError(f"a plane's uncertainty needs 4 points, got {n}")
    s2 = float(residuals @ residuals) / (n - 3) * inflation
    q = points - points.mean(axis=0)
    qq = np.column_stack([q @ e1, q @ e2])
    return s2 / n, s2 * np.linalg.inv(qq.T @ qq)


def rounding_covariance(
    z_mm: np.ndarray, plane_xy: np.ndarray, step_mm: float, noise_mm: float
) -> tuple[float, np.ndarray]:
    """What rounding depths to ``step_mm`` does to a plane fitted through them: the variance of
    its offset (mm^2, along the depth) and the 2x2 covariance of its tilt (rad^2), where the true
    depths are ``z_mm`` (the fitted plane's, at the same pixels), ``plane_xy`` the pixels'
    in-plane coordinates (mm, any origin) and ``noise_mm`` the depth noise's sigma before
    rounding (``noise_before_rounding`` gives the least the samples allow).

    With Gaussian noise of sigma s before rounding, rounding moves a sample at depth z by
    step * sum_k (-1)^k sin(2 pi k z / step) / (pi k) * exp(-2 (pi k s / step)^2) on average: a
    sawtooth that the noise smooths away once s is over about a third of the step. A tilted face
    spreads its depths over several steps and the sawtooth averages out over its pixels; a face
    seen straight on does not, and one whose depths span under a step becomes a staircase that
    tilts the fit. Where within a step the face lies cannot be told from its rounded samples
    (with little noise they all have one value), so the sawtooth's phase is taken as unknown,
    and these are the plane's moments over it (for one depth and no noise, an offset sigma of
    step / sqrt(12)), the largest over the slopes the rounded face cannot tell from its fit. Less
    noise leaves more of the sawtooth, so a noise that errs low makes these err high.
    """
    n = len(z_mm)
    if step_mm <= 0 or n < 3:
        return 0.0, np.zeros((2, 2))
    s2 = noise_mm * noise_mm
    k = np.arange(1, _ROUNDING_HARMONICS + 1)
    amp = step_mm / (np.pi * k) * np.exp(-2.0 * (np.pi * k / step_mm) ** 2 * s2)
    # The harmonics left out: at most the last one's damping, times the sawtooth's tail, times
    # how little the face's spread cancels them (the largest |mean e^(i angle)| of the top
    # quarter of the harmonics kept, whose envelope falls with k where the depths spread).
    last = float(amp[-1] * k[-1] * np.pi / step_mm)
    tail = 0.0
    if last > 1e-9:
        top = k[3 * len(k) // 4 :]
        angle = 2.0 * np.pi * np.outer(z_mm / step_mm, top)
        spread = float(np.max(np.hypot(np.cos(angle).mean(axis=0), np.sin(angle).mean(axis=0))))
        tail = (step_mm / np.pi) ** 2 * (np.pi**2 / 6.0 - np.sum(1.0 / k**2)) * (last * spread) ** 2
    k, amp = k[amp > 1e-9 * step_mm], amp[amp > 1e-9 * step_mm]
    if len(k) == 0:
        return float(tail / 2.0), np.zeros((2, 2))
    q = plane_xy - plane_xy.mean(axis=0)
    solve = np.linalg.solve(q.T @ q, q.T)  # (2, n): a depth error pattern's tilt, least squares
    # The fit's own slope is as unsure as the rounding: a step over the face's extent is what a
    # face rounded to one or two values cannot tell apart. The moments are the largest over it.
    # Each slope's tilt covariance may be flat in one direction (a staircase along the other),
    # and which slope the face has is unknown, so the tilt is the largest variance over all of
    # them in every direction: a covariance that holds each.
    reach = step_mm / np.maximum(np.ptp(q, axis=0), 1e-9)
    offset_var, tilt_var = 0.0, 0.0
    for dx in (-1.0, 0.0, 1.0):
        for dy in (-1.0, 0.0, 1.0):
            moments = _rounding_moments(z_mm + q @ (reach * (dx, dy)), solve, k, amp, step_mm)
            offset_var = max(offset_var, moments[0])
            tilt_var = max(tilt_var, float(np.linalg.eigvalsh(moments[1])[-1]))
    return offset_var + float(tail / 2.0), tilt_var * np.eye(2)


def _rounding_moments(
    z_mm: np.ndarray, solve: np.ndarray, k: np.ndarray, amp: np.ndarray, step_mm: float
) -> tuple[float, np.ndarray]:
    """The offset variance and tilt covariance of the sawtooth's harmonics ``k`` (amplitudes
    ``amp``) at depths ``z_mm``, over their unknown phase (each of sin and cos weighs 1/2)."""
    angle = 2.0 * np.pi * np.outer(z_mm / step_mm, k)
    waves = np.concatenate([np.sin(angle), np.cos(angle)], axis=1) * np.tile(amp, 2)  # (n, 2K)
    offset_var = float(np.sum(waves.mean(axis=0) ** 2)) / 2.0
    tilts = solve @ (waves - waves.mean(axis=0))  # (2, 2K)
    return offset_var, tilts @ tilts.T / 2.0


def noise_before_rounding(
    z_obs_mm: np.ndarray, plane_xy: np.ndarray, step_mm: float, rms_mm: float, inflation: float
) -> float:
    """A lower bound (mm) on the sigma of the depth noise before rounding to ``step_mm``, from
    the rounded depths ``z_obs_mm`` of a plane (``plane_xy``: their in-plane coordinates,
    ``rms_mm``: their rms about the fitted plane, ``inflation``: how many neighbouring pixels
    share one error, ``depth_inflation``).

    Two bounds, the larger is taken. Rounding adds at most step^2 / 4 to the samples' variance
    (a face at one depth split evenly over two steps), so the noise is at least the rms less
    that. Where that leaves the sawtooth undamped, the samples' histogram says more: how the
    rounded values mix where the plane crosses from one step to the next is the noise's width.
    So the plane and the noise are fitted to the rounded samples by their likelihood (each
    sample's step is an interval of the plane plus Gaussian noise), and the bound is the 95 %
    lower confidence bound of the noise's profile likelihood, on a grid and rounded down to it,
    with the likelihood divided by the inflation, since neighbouring pixels are not
    independent. Samples that all have one value, or split cleanly at one crossing, allow no
    noise at all, and the bound stays the rms's; so does a face whose pixels do not span a plane
    (then its plane and its noise cannot be told apart), and input that is not finite.
    """
    floor = float(np.sqrt(max(rms_mm * rms_mm - step_mm * step_mm / 4.0, 0.0)))
    z = np.asarray(z_obs_mm, dtype=float)
    if (
        not floor < _UNDAMPED_NOISE * step_mm  # also where the rms is not finite
        or len(z) < 20
        or not (np.all(np.isfinite(z)) and np.all(np.isfinite(plane_xy)) and inflation < np.inf)
    ):
        return floor
    steps = z / step_mm
    k = np.rint(steps)
    q = plane_xy - plane_xy.mean(axis=0)
    design = np.column_stack([np.ones(len(k)), q / np.maximum(np.ptp(q, axis=0), 1e-9)])
    if (
        np.ptp(k) < 1
        or np.max(np.abs(steps - k)) > 1e-3  # not on the unit's grid (resampled or averaged)
        or np.linalg.matrix_rank(design) < 3
    ):
        return floor
    beta = np.linalg.lstsq(design, k, rcond=None)[0]
    # From wide to narrow, each fit starting at the last one's plane, until the profile has
    # fallen out of the interval (on a design of full rank it had one peak in every trial); the
    # bound is the grid's next narrower noise below the last one inside, so that it errs low
    # between grid points.
    drop = _PROFILE_DROP * max(inflation, 1.0)
    best, bound = -np.inf, 0.0
    for i, sigma in enumerate(_NOISE_GRID):
        beta, loglik = _interval_fit(design, k, sigma, beta)
        best = max(best, loglik)
        if loglik < best - drop:
            bound = float(_NOISE_GRID[i])
            break
    return max(floor, bound * step_mm)


def disparity_rounding(
    z_obs_mm: np.ndarray,
    z_plane_mm: np.ndarray,
    plane_xy: np.ndarray,
    scale_mm: float,
    unit_mm: float,
    inflation: float,
) -> tuple[float, np.ndarray, float]:
    """What the matcher's sub-pixel disparity steps do to a plane fitted through one frame's
    depths: its offset variance (mm^2, along the depth), tilt covariance (rad^2) and the step at
    the face (mm), as ``rounding_covariance`` states them for the depth's unit. ``z_obs_mm`` are
    the delivered depths, ``z_plane_mm`` the fitted plane's at the same pixels, ``plane_xy``
    their in-plane coordinates, ``scale_mm`` the grid's constant at the face
    (DisparityGrid.scale_at; 0: not known, and nothing is stated) and ``unit_mm`` the depth's
    unit.

    The device's depth is scale / n for a whole number n of sub-pixel steps, and a plane's
    inverse depth is affine in its pixels, so on the grid of n the steps are a uniform rounding
    of a plane: what ``noise_before_rounding`` and ``rounding_covariance`` take, in steps. One
    step is z^2 / scale mm at the face, which carries their answer back to millimetres. Depth
    that lies within half its unit of scale / n everywhere (one frame's, or frames that all
    agreed) is put back on its whole steps, so the noise is read from how the steps mix; where
    averaged frames disagreed it lies between the steps and keeps the rms's bound. Where a step
    is no coarser than the unit, the unit's own term states the rounding, and this states
    nothing. Raises ValueError where the depths are not finite and positive.
    """
    none = (0.0, np.zeros((2, 2)), 0.0)
    z_obs = np.asarray(z_obs_mm, dtype=float)
    z_plane = np.asarray(z_plane_mm, dtype=float)
    if not scale_mm > 0 or len(z_obs) < 3:
        return none
    if not np.all(np.isfinite(z_obs) & (z_obs > 0) & np.isfinite(z_plane) & (z_plane > 0)):
        # A plane behind the camera, or depth that is not a depth: stating nothing would be the
        # confident direction, so the ROI is refused instead (locate.py catches it).
        raise ValueError("the top plane's depths are not all finite and in front of the camera")
    step_mm = float(np.mean(z_plane) ** 2 / scale_mm)
    if not step_mm > unit_mm:
        return none
    n_obs, n_plane = scale_mm / z_obs, scale_mm / z_plane
    if np.all(on_disparity_grid(z_obs, scale_mm, unit_mm)):
        n_obs = np.rint(n_obs)
    rms = float(np.sqrt(np.mean((n_obs - n_plane) ** 2)))
    noise = noise_before_rounding(n_obs, plane_xy, 1.0, rms, inflation)
    offset_var, tilt_cov = rounding_covariance(n_plane, plane_xy, 1.0, noise)
    return offset_var * step_mm**2, tilt_cov * step_mm**2, step_mm


def on_disparity_grid(z_mm: np.ndarray, scale_mm: float, unit_mm: float) -> np.ndarray:
    """Which depths (mm, > 0) can be one frame's from the matcher: within half the depth's unit
    of scale / n for a whole n (``scale_mm``: QualityMode.disparity_grid), the unit's rounding
    after the matcher."""
    z = np.asarray(z_mm, dtype=float)
    ok = np.isfinite(z) & (z > 0)
    safe = np.where(ok, z, scale_mm)
    whole = np.maximum(np.rint(scale_mm / safe), 1.0)
    return np.asarray(ok & (np.abs(safe - scale_mm / whole) <= unit_mm / 2.0 + 1e-9))


def _interval_fit(
    design: np.ndarray, k: np.ndarray, sigma: float, beta: np.ndarray
) -> tuple[np.ndarray, float]:
    """The plane (``design @ beta``, in steps) that best explains samples rounded to the steps
    ``k`` under Gaussian noise of ``sigma`` steps, by Newton's method from ``beta`` (the
    log-likelihood is concave in the plane), and its log-likelihood."""
    loglik, grad, hess = _interval_loglik(design, k, sigma, beta)
    for _ in range(_NEWTON_STEPS):
        try:
            step = np.linalg.solve(hess, -grad)
        except np.linalg.LinAlgError:
            break
        for _ in range(30):  # halve until the likelihood rises
            trial = _interval_loglik(design, k, sigma, beta + step)
            if trial[0] >= loglik:
                break
            step = step / 2.0
        else:
            break
        beta = beta + step
        gain = trial[0] - loglik
        loglik, grad, hess = trial
        if gain < 1e-9:
            break
    return beta, loglik


def _interval_loglik(
    design: np.ndarray, k: np.ndarray, sigma: float, beta: np.ndarray
) -> tuple[float, np.ndarray, np.ndarray]:
    """Log-likelihood of the rounded steps ``k`` (each the interval k +- 1/2 of the plane plus
    noise of ``sigma``), with its gradient and Hessian in ``beta``."""
    mu = design @ beta
    a, b = (k - 0.5 - mu) / sigma, (k + 0.5 - mu) / sigma
    log_p = _log_normal_interval(a, b)
    # d log P / d mu = (phi(a) - phi(b)) / (sigma P); its derivative follows from phi' = -x phi.
    pa, pb = np.exp(_LOG_PHI0 - a * a / 2.0 - log_p), np.exp(_LOG_PHI0 - b * b / 2.0 - log_p)
    d1 = (pa - pb) / sigma
    d2 = (a * pa - b * pb) / sigma**2 - d1 * d1
    return float(log_p.sum()), design.T @ d1, (design * d2[:, None]).T @ design


def _log_normal_interval(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """log(Phi(b) - Phi(a)) for a < b, accurate far into either tail for intervals that are
    not tiny (here they are at least 1/1.5 sigma wide)."""
    # With Q the upper tail: both ends above 0, Q(a) - Q(b); both below, Q(-b) - Q(-a); across 0,
    # 1 - Q(-a) - Q(b). Each from Q of |a| and |b|, in logs where both are tails.
    out = np.empty(len(a))
    upper, lower = a > 0, b < 0
    across = ~(upper | lower)
    for m, near, far in ((upper, a, b), (lower, -b, -a)):
        log_near, log_far = _log_upper_tail(near[m]), _log_upper_tail(far[m])
        out[m] = log_near + np.log1p(-np.exp(log_far - log_near))
    tails = np.exp(_log_upper_tail(-a[across])) + np.exp(_log_upper_tail(b[across]))
    out[across] = np.log1p(-tails)
    return out


def _log_upper_tail(x: np.ndarray) -> np.ndarray:
    """log Q(x) = log P(N(0,1) > x) for x >= 0, from erfc's Chebyshev fit in Numerical Recipes
    (relative error under 1.2e-7 everywhere), in logs so that it holds far into the tail."""
    z = x / np.sqrt(2.0)
    t = 1.0 / (1.0 + 0.5 * z)
    poly = np.zeros_like(t)
    for c in _ERFC_FIT[:0:-1]:
        poly = (poly + c) * t
    return np.log(t) - z * z + _ERFC_FIT[0] + poly - np.log(2.0)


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
