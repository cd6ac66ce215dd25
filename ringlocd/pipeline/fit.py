"""Stage 5, fit: deterministic geometric fits (no RANSAC, no random numbers anywhere).

- A robust plane through the ring's top face: iteratively reweighted least squares with Tukey's
  biweight, so stray pixels (mixed edges, the wall) lose their weight instead of being sampled away.
- Gray-image edge points back-projected onto that plane. This is the exact perspective correction:
  the centre of a projected circle's ellipse is not the projection of the circle's centre, but a
  point on the ellipse back-projected onto the circle's own plane lies on the circle itself.
- One centre with two radii fitted to the rim and the hole at once (they are concentric), first
  algebraically (linear), then geometrically (Gauss-Newton on point-to-circle distance).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ringlocd.pipeline.numeric import median, norms

TUKEY_C = 4.685  # biweight constant: 95 % efficiency under Gaussian noise


@dataclass(frozen=True)
class Plane:
    """n . p + d = 0, with the unit normal ``n`` pointing toward the camera."""

    normal: np.ndarray
    d: float
    rms_mm: float
    inliers: int

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Positive on the camera's side of the plane."""
        return points @ self.normal + self.d

    def intersect(self, rays: np.ndarray) -> np.ndarray:
        """Where rays from the camera centre (N, 3) meet the plane."""
        t = -self.d / (rays @ self.normal)
        return rays * t[:, None]


def mad_scale(r: np.ndarray) -> float:
    """The robust sigma of ``r``: 1.4826 times its median absolute deviation."""
    return float(1.4826 * median(np.abs(r - median(r))))


def fit_plane(points: np.ndarray, iterations: int = 4, floor_mm: float = 0.5) -> Plane:
    """Robust plane through (N >= 3) points; raises ValueError if they are degenerate.

    The robust scale is taken once, from the residuals of the plain least-squares plane, and
    kept: re-estimating it every iteration costs two medians and changes nothing that matters.
    """
    if len(points) < 3:
        raise ValueError(f"a plane needs 3 points, got {len(points)}")
    w = np.ones(len(points))
    normal = np.zeros(3)
    centroid = points.mean(axis=0)
    cutoff = 0.0
    for it in range(iterations):
        centroid = (w[:, None] * points).sum(axis=0) / w.sum()
        q = points - centroid
        cov = (w[:, None] * q).T @ q
        evals, evecs = np.linalg.eigh(cov)
        if evals[1] <= 1e-9 * max(evals[2], 1e-12):
            raise ValueError("points are collinear")
        normal = evecs[:, 0]
        r = q @ normal
        if it == 0:
            cutoff = TUKEY_C * max(mad_scale(r), floor_mm)
        u = r / cutoff
        w = np.where(np.abs(u) < 1, (1 - u * u) ** 2, 0.0)
        if w.sum() < 3:
            w = np.ones(len(points))
            break
    if normal @ centroid > 0:  # point it toward the camera at the origin
        normal = -normal
    r = (points - centroid) @ normal
    used = w > 0
    return Plane(
        normal, float(-normal @ centroid), float(np.sqrt(np.mean(r[used] ** 2))), int(used.sum())
    )


def plane_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane, chosen deterministically from the normal."""
    ref = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = ref - normal * (ref @ normal)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(normal, e1)


@dataclass(frozen=True)
class Circles:
    """A common centre (plane coordinates, mm) with one radius per edge set.

    ``cov`` is the covariance of (centre x, centre y, radius per set) in mm^2, from the residuals
    of each set and how correlated they are along the contour (see ``correlation_inflation``).
    """

    centre: np.ndarray
    radii: tuple[float, ...]
    rms_mm: float
    used: tuple[int, ...]
    cov: np.ndarray


def correlation_inflation(residuals: np.ndarray, max_lag: int = 24) -> float:
    """How many times the variance of a mean exceeds the independent-sample value, for a series
    of residuals in their natural order: 1 + 2 * (sum of autocorrelations), summed until the
    autocorrelation first drops to zero (the initial-positive-sequence window of Geyer).

    Neighbouring edge samples share blur and image noise, and systematic shape errors correlate
    over long stretches; both make fewer samples independent than there are. Measured per ROI, so
    a blurrier or dirtier image states a larger uncertainty by itself.
    """
    r = residuals - residuals.mean()
    var = float(r @ r)
    if len(r) < 4 or var <= 0:
        return 1.0
    tau = 1.0
    for lag in range(1, min(max_lag, len(r) // 2)):
        rho = float(r[lag:] @ r[:-lag]) / var
        if rho <= 0:
            break
        tau += 2.0 * rho
    return tau


def residual_variance(res: np.ndarray) -> float:
    """One edge set's residual variance (3 parameters fitted per set), times its correlation
    along the contour: the variance a fit should weigh that set's points by."""
    return float(res @ res) / max(len(res) - 3, 1) * correlation_inflation(res)


def _algebraic(sets: list[np.ndarray]) -> tuple[np.ndarray, list[float]]:
    rows, rhs = [], []
    for k, pts in enumerate(sets):
        block = np.zeros((len(pts), 2 + len(sets)))
        block[:, 0:2] = 2 * pts
        block[:, 2 + k] = 1.0
        rows.append(block)
        rhs.append((pts**2).sum(axis=1))
    sol, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    c = sol[:2]
    radii = [float(np.sqrt(max(ck + c @ c, 1e-12))) for ck in sol[2:]]
    return c, radii


def _jacobian(pts: np.ndarray, c: np.ndarray, k: int, n_sets: int) -> tuple[np.ndarray, np.ndarray]:
    """The rows of set ``k``'s point-to-circle residuals |p - c| - r_k with respect to (cx, cy,
    one radius per set), and the distances |p - c|."""
    diff = pts - c
    dist = np.maximum(norms(diff, axis=1), 1e-9)
    block = np.zeros((len(pts), 2 + n_sets))
    block[:, 0:2] = -diff / dist[:, None]
    block[:, 2 + k] = -1.0
    return block, dist


def _geometric(
    sets: list[np.ndarray], c: np.ndarray, radii: list[float], iterations: int = 3
) -> tuple[np.ndarray, list[float]]:
    params = np.concatenate([c, radii])
    for _ in range(iterations):
        jac, res = [], []
        for k, pts in enumerate(sets):
            block, dist = _jacobian(pts, params[:2], k, len(sets))
            jac.append(block)
            res.append(dist - params[2 + k])
        step, *_ = np.linalg.lstsq(np.vstack(jac), -np.concatenate(res), rcond=None)
        params = params + step
        if np.abs(step).max() < 1e-9:
            break
    return params[:2], [float(r) for r in params[2:]]


def _residuals(sets: list[np.ndarray], c: np.ndarray, radii: list[float]) -> list[np.ndarray]:
    return [norms(p - c, axis=1) - r for p, r in zip(sets, radii, strict=True)]


def _covariance(sets: list[np.ndarray], c: np.ndarray, radii: list[float]) -> np.ndarray:
    """Gauss-Newton covariance of (cx, cy, radii...), each set weighted by its own residual
    variance inflated for the correlation along the contour."""
    info = np.zeros((2 + len(sets), 2 + len(sets)))
    for k, (pts, res) in enumerate(zip(sets, _residuals(sets, c, radii), strict=True)):
        jac, _ = _jacobian(pts, c, k, len(sets))
        info += jac.T @ jac / max(residual_variance(res), 1e-12)
    return np.asarray(np.linalg.inv(info))


def near_circles(sets: list[np.ndarray], c: np.ndarray, radii: list[float]) -> list[np.ndarray]:
    """Per set, the points within 3 robust sigmas (at least 0.05 mm) of their circle's median
    residual: what the second pass of ``fit_concentric`` keeps."""
    out = []
    for r in _residuals(sets, c, radii):
        out.append(np.abs(r - median(r)) <= max(3.0 * mad_scale(r), 0.05))
    return out


def fit_concentric(sets: list[np.ndarray], min_points: int = 12) -> Circles:
    """Fit concentric circles to point sets (each (N_k, 2)); two robust passes.

    Points further than 3 robust sigmas (at least 0.05 mm) from their circle after the first pass
    are dropped before the second. Raises ValueError if a set has too few points.
    """
    for k, pts in enumerate(sets):
        if len(pts) < min_points:
            raise ValueError(f"edge set {k} has {len(pts)} points, need {min_points}")
    c, radii = _geometric(sets, *_algebraic(sets))
    kept = [pts[m] for pts, m in zip(sets, near_circles(sets, c, radii), strict=True)]
    if all(len(p) >= min_points for p in kept):
        sets = kept
        c, radii = _geometric(sets, c, radii)
    res = np.concatenate(_residuals(sets, c, radii))
    return Circles(
        c,
        tuple(radii),
        float(np.sqrt(np.mean(res**2))),
        tuple(len(p) for p in sets),
        _covariance(sets, c, radii),
    )


def radial_response(
    sets: list[np.ndarray], circles: Circles, shifts: list[np.ndarray]
) -> np.ndarray:
    """How the fitted (centre x, centre y, radius per set) move if every point moves radially
    (outward from the centre) by its ``shifts`` entry: the fit's linear response, to first
    order around ``circles``."""
    jac, rhs = [], []
    for k, (pts, shift) in enumerate(zip(sets, shifts, strict=True)):
        block, _ = _jacobian(pts, circles.centre, k, len(sets))
        jac.append(block)
        rhs.append(-shift)  # the residuals grow by the shift; the step that cancels it
    step, *_ = np.linalg.lstsq(np.vstack(jac), np.concatenate(rhs), rcond=None)
    return np.asarray(step)


def robust_mean(values: np.ndarray, iterations: int = 4, floor: float = 0.5) -> float:
    """Tukey-biweight location of ``values``: a mean that ignores gross outliers.

    Unlike the median it is not stuck on the steps of depth rounded to whole millimetres.
    """
    if len(values) == 0:
        raise ValueError("no values")
    m = float(median(values))
    cutoff = TUKEY_C * max(mad_scale(values), floor)
    for _ in range(iterations):
        u = (values - m) / cutoff
        w = np.where(np.abs(u) < 1, (1 - u * u) ** 2, 0.0)
        if w.sum() <= 0:
            break
        m = float((w * values).sum() / w.sum())
    return m
