"""Stage 5, cone: the ring's tilt from its outline, joined with the tilt the depth gives.

The gray edges' rays from the camera form a cone. Only the ring's own plane cuts that cone in two
concentric circles; a plane tilted by a few degrees from it cuts ellipses, and the circles fitted
there leave a residual that goes round the outline twice (the ellipse's second harmonic). So the
circles' fit tells the plane's tilt as well as its centre.

The depth's top-face plane is 1-3 degrees off in the noisy modes (400P, far rings), and the
entry point, 3 mm below the top along the normal, moves sideways with that error. Here the tilt
is fitted with the circles (Gauss-Newton on the centre, the radii and two tilt angles), and the
depth's tilt enters as a prior with its own covariance. Seen straight on, the outline says
nothing about the tilt to first order (an ellipse's flattening grows with the tilt's square), so
the prior carries it there; at 30-45 degrees the outline carries it. The plane turns about the
pivot (the circles' centre on the depth's plane), so the depth still says how far away it is.

Measured on 12 scenes x 2 frames per cell (`bench robustness` scenes): the normal's error falls
from 2.2 to 1.2 degrees (sd) in dynamic_fast, and stays at 0.3-0.6 degrees where the depth is
good. This fit's own covariance is not published. It is calibrated on nominal images (lateral
z-score rms 0.98) but understated by 1.2-1.6 times in oneshot, 400P and heavy blur: the edges'
systematic errors there (dots, blur, lighting of the rounded edge) follow the outline's first
and second harmonics, which the centre and the tilt absorb, so no residual shows them. The pose
keeps the covariance of the circles on the depth's plane, whose residuals carry the tilt
error's ellipse, and which holds this fit's estimate (refine.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ringlocd.pipeline.fit import (
    Circles,
    fit_concentric,
    near_circles,
    plane_basis,
    residual_variance,
)
from ringlocd.pipeline.numeric import norms

_STEP_RAD = 1e-4  # finite difference for the edge coordinates' response to the tilt
_ITERATIONS = 8
_CONVERGED = 1e-5  # mm and rad: far below anything the pose states
_REWEIGHTED = 3  # the first iterations re-weigh the sets from their residuals as the tilt settles
_MAX_TILT_RAD = 0.35  # a pull this far from the depth's plane is not a small correction
# The outline and the depth disagree on the tilt beyond chance (chi-square, 2 dof, 99.9 %): one
# of them is wrong, and the depth's plane is the one the published covariance describes.
_MAX_PULL = 13.8
_MIN_POINTS = 12  # per edge set, as fit.fit_concentric needs


@dataclass(frozen=True)
class Cone:
    """The outline's plane: its unit normal (toward the camera) and the top face's centre on it
    (mm, camera frame)."""

    normal: np.ndarray
    centre: np.ndarray


def _tilted(
    normal: np.ndarray, e1: np.ndarray, e2: np.ndarray, ts: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The normal moved by t[0] along e1 and t[1] along e2 (small angles), with its basis, for
    each row t of ``ts`` (m, 2): three (m, 3) arrays."""
    n = normal + ts[:, 0:1] * e1 + ts[:, 1:2] * e2
    n /= norms(n, axis=1, keepdims=True)
    f1 = e1 - (n @ e1)[:, None] * n
    f1 /= norms(f1, axis=1, keepdims=True)
    f2 = np.column_stack(
        [
            n[:, 1] * f1[:, 2] - n[:, 2] * f1[:, 1],
            n[:, 2] * f1[:, 0] - n[:, 0] * f1[:, 2],
            n[:, 0] * f1[:, 1] - n[:, 1] * f1[:, 0],
        ]
    )
    return n, f1, f2


class _Problem:
    """The edge points' residuals about concentric circles on the plane through ``pivot``
    tilted by t from ``normal``; each point is moved radially by its offset (mm) first. The
    sets are held as one array with a set index, so one evaluation is a few array operations."""

    def __init__(
        self,
        rays: list[np.ndarray],
        offsets: list[np.ndarray],
        pivot: np.ndarray,
        normal: np.ndarray,
    ) -> None:
        self.rays = np.concatenate(rays)
        self.offsets = np.concatenate(offsets)
        self.set_of = np.concatenate([np.full(len(r), k) for k, r in enumerate(rays)])
        self.n_sets = len(rays)
        self.pivot, self.normal = pivot, normal
        self.e1, self.e2 = plane_basis(normal)

    def points(self, ts: np.ndarray) -> np.ndarray:
        """Plane coordinates (around the pivot) of every point at each tilt in ``ts`` (m, 2):
        (m, N, 2)."""
        n, f1, f2 = _tilted(self.normal, self.e1, self.e2, ts)
        basis = np.stack([f1, f2], axis=1)  # (m, 2, 3)
        scale = (n @ self.pivot)[:, None] / (self.rays @ n.T).T  # (m, N)
        p = self.rays[None, :, :] * scale[:, :, None] - self.pivot
        q = p @ basis.transpose(0, 2, 1)  # (m, N, 2); a batched matmul, einsum was 15 times slower
        radial = q / np.maximum(norms(q, axis=2, keepdims=True), 1e-9)
        return np.asarray(q + self.offsets[None, :, None] * radial)

    def linearised(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The residuals of every point and their Jacobian in (cx, cy, one radius per set, t1,
        t2); the tilt's columns by finite differences."""
        k = self.n_sets
        t = p[2 + k :]
        q = self.points(np.vstack([t, t + _STEP_RAD * np.eye(2)]))
        diff = q[0] - p[:2]
        dist = np.maximum(norms(diff, axis=1), 1e-9)
        unit = diff / dist[:, None]
        jac = np.zeros((len(dist), 4 + k))
        jac[:, 0:2] = -unit
        jac[np.arange(len(dist)), 2 + self.set_of] = -1.0
        for i in range(2):
            jac[:, 2 + k + i] = np.sum(unit * (q[1 + i] - q[0]), axis=1) / _STEP_RAD
        return dist - p[2 + self.set_of], jac


def fit_cone(
    rays: list[np.ndarray],
    offsets: list[np.ndarray],
    pivot: np.ndarray,
    normal: np.ndarray,
    prior_cov: np.ndarray,
    prior_basis: tuple[np.ndarray, np.ndarray],
) -> Cone | None:
    """Fit concentric circles and the plane's tilt to the edge rays (rim, hole), from the plane
    through ``pivot`` with ``normal``, whose tilt covariance from the depth (``prior_cov``,
    rad^2, about the unit vectors ``prior_basis``) is the prior. ``offsets`` move each point
    radially (mm: the rounded edge's correction). Points far off the circles on the depth's
    plane are left out first, as fit.fit_concentric leaves them out.

    None (the caller keeps the depth's plane) where too few points are left, the equations are
    singular, the fit does not settle, or the outline pulls the tilt further from the depth's
    than the two can both be right (beyond the prior's 99.9 % ellipse)."""
    start = _Problem(rays, offsets, pivot, normal)
    flat = start.points(np.zeros((1, 2)))[0]
    first = [flat[start.set_of == k] for k in range(len(rays))]
    try:
        circles = fit_concentric(first)
    except ValueError:
        return None
    keep = near_circles(first, circles.centre, list(circles.radii))
    if min(int(m.sum()) for m in keep) < _MIN_POINTS:
        return None
    prob = _Problem(
        [r[m] for r, m in zip(rays, keep, strict=True)],
        [o[m] for o, m in zip(offsets, keep, strict=True)],
        pivot,
        normal,
    )
    try:
        p = _solve(prob, circles, _prior_info(prior_cov, prior_basis, prob))
    except np.linalg.LinAlgError:
        return None
    if p is None:
        return None
    n, f1, f2 = _tilted(normal, prob.e1, prob.e2, p[None, 2 + prob.n_sets :])
    return Cone(normal=n[0], centre=pivot + p[0] * f1[0] + p[1] * f2[0])


def _prior_info(
    prior_cov: np.ndarray, prior_basis: tuple[np.ndarray, np.ndarray], prob: _Problem
) -> np.ndarray:
    """The prior's information matrix about the problem's own tilt basis (the depth's plane
    fit and ICP's normal differ slightly, and plane_basis switches its reference axis)."""
    rot = np.array([[prob.e1 @ b for b in prior_basis], [prob.e2 @ b for b in prior_basis]])
    return np.asarray(np.linalg.inv(rot @ prior_cov @ rot.T))


def _solve(prob: _Problem, circles: Circles, prior_info: np.ndarray) -> np.ndarray | None:
    """Gauss-Newton from ``circles`` at zero tilt: the parameters, or None where the fit leaves
    the small-angle range, does not settle, or pulls beyond the prior's 99.9 % ellipse."""
    k = prob.n_sets
    p = np.concatenate([circles.centre, circles.radii, np.zeros(2)])
    w = np.zeros(0)
    for it in range(_ITERATIONS):
        res, jac = prob.linearised(p)
        if it < _REWEIGHTED:
            w = _weights(res, prob.set_of, k)
        step = -np.linalg.solve(*_normal_equations(res, jac, w, prior_info, p[2 + k :]))
        p = p + step
        if not np.all(np.isfinite(p)) or np.linalg.norm(p[2 + k :]) > _MAX_TILT_RAD:
            return None
        if np.abs(step).max() < _CONVERGED:
            t = p[2 + k :]
            return p if float(t @ prior_info @ t) <= _MAX_PULL else None
    return None


def _weights(res: np.ndarray, set_of: np.ndarray, n_sets: int) -> np.ndarray:
    """Per point, 1 / (its set's residual variance times the set's correlation along the
    outline)."""
    w = np.zeros(n_sets)
    for k in range(n_sets):
        w[k] = 1.0 / max(residual_variance(res[set_of == k]), 1e-12)
    return np.asarray(w[set_of])


def _normal_equations(
    res: np.ndarray, jac: np.ndarray, w: np.ndarray, prior_info: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Information matrix and gradient of the weighted residuals plus the tilt prior."""
    h = jac.T @ (w[:, None] * jac)
    g = jac.T @ (w * res)
    h[-2:, -2:] += prior_info
    g[-2:] += prior_info @ t
    return h, g
