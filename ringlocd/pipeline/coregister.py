"""Depth-to-gray registration measured on each ring (issue 11, depth misregistration).

A lateral error ``d`` (px) in the registration of the depth map to the gray grid moves a plane
tilted by theta along the line of sight by ``|d| * z / fx * tan(theta)``: at 570 mm and 40 deg a
1 px error is 0.5 mm at the entry point. The residuals of a plane fit cannot show it (the shifted
plane is still a plane), but the ring's walls can: the depth map shows the 3 mm steps of the rim
and the hole, and the gray edges say where they must be. This module predicts, from the gray
geometry (centre and normal), the height of the first surface each pixel's ray meets, and finds
the image shift of the measured heights against it (Gauss-Newton, MAP with the camera's stated
registration as the prior). Stereo edge fattening grows the rim outward and the hole inward by
the same amount all round, so it does not move the estimate.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ringlocd.frames import Intrinsics
from ringlocd.geometry import RING
from ringlocd.pipeline.cloud import pixel_rays
from ringlocd.pipeline.numeric import norms
from ringlocd.pipeline.uncertainty import depth_inflation

_LEVELS = np.linspace(RING.height_mm, 0.0, 13)  # heights (mm above the skin) the rays are cut at
_REACH_MM = RING.outer_radius_mm + 4.0  # pixels further from the axis than this are not used
_SOFT_PX = 1.0  # the model's edges are softened by this Gaussian (px) for its gradient
_ITERATIONS = 3


@dataclass(frozen=True)
class Shift:
    """The estimated image shift (px) of the depth map against the gray grid and its 2x2 cov."""

    d: np.ndarray
    cov: np.ndarray
    pixels: int


def _model(
    us: np.ndarray, vs: np.ndarray, top: np.ndarray, normal: np.ndarray, intr: Intrinsics
) -> tuple[np.ndarray, np.ndarray]:
    """Height (mm above the skin) of the first ring surface each pixel's ray meets, and the
    radial distance of its ray at the top plane (mm)."""
    rays = pixel_rays(us.ravel().astype(float), vs.ravel().astype(float), intr)
    rn = rays @ normal
    k = normal @ top  # top plane: n . X = k
    height = np.zeros(len(rays))
    hit = np.zeros(len(rays), dtype=bool)
    radial_top = np.zeros(len(rays))
    for i, h in enumerate(_LEVELS):
        t = (k - (RING.height_mm - h)) / rn
        x = rays * t[:, None]
        rel = x - top
        radial = norms(rel - np.outer(rel @ normal, normal), axis=1)
        if i == 0:
            radial_top = radial
        inside = (radial >= RING.hole_radius_mm) & (radial <= RING.outer_radius_mm) & ~hit
        height[inside] = h
        hit |= inside
    return height.reshape(us.shape), radial_top.reshape(us.shape)


_ROW = 4096  # cv2.remap takes maps narrower than 32767: the positions go in rows of this many


def _sample(img: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    """``img`` bilinearly at the (float32) pixel positions ``mx``, ``my``."""
    n = len(mx)
    rows = max(1, -(-n // _ROW))
    pad = rows * _ROW - n if n > _ROW else 0
    shape = (rows, _ROW) if n > _ROW else (1, n)
    px = np.pad(mx, (0, pad)).reshape(shape)
    py = np.pad(my, (0, pad)).reshape(shape)
    out = cv2.remap(img.astype(np.float32), px, py, cv2.INTER_LINEAR)
    return np.asarray(out.ravel()[:n], dtype=np.float64)


def estimate_shift(
    u: np.ndarray,
    v: np.ndarray,
    above_mm: np.ndarray,
    top: np.ndarray,
    normal: np.ndarray,
    intr: Intrinsics,
    prior_px: float,
) -> Shift:
    """The depth map's shift against the gray grid at this ring: depth sampled at gray pixel p
    belongs to p + d. ``above_mm`` is each depth pixel's height above the top plane (negative
    below it); ``top`` and ``normal`` come from the gray edges on that plane."""
    prior = np.eye(2) * prior_px**2
    if prior_px <= 0 or len(u) < 50:
        return Shift(np.zeros(2), prior, 0)
    ui, vi = np.rint(u).astype(int), np.rint(v).astype(int)
    u0, v0 = ui.min() - 3, vi.min() - 3
    gw, gh = ui.max() - u0 + 4, vi.max() - v0 + 4
    gv, gu = np.mgrid[v0 : v0 + gh, u0 : u0 + gw]
    model, radial = _model(gu, gv, top, normal, intr)
    soft = cv2.GaussianBlur(model.astype(np.float32), (0, 0), _SOFT_PX)
    gy, gx = (np.asarray(g) for g in np.gradient(soft.astype(np.float64)))
    measured = np.clip(above_mm + RING.height_mm, 0.0, RING.height_mm)
    use = (radial[vi - v0, ui - u0] < _REACH_MM) & (above_mm > -2 * RING.height_mm - 2.0)
    use &= above_mm < 2.0
    if use.sum() < 50:
        return Shift(np.zeros(2), prior, int(use.sum()))
    pu, pv, m = (ui - u0)[use].astype(np.float32), (vi - v0)[use].astype(np.float32), measured[use]
    d = np.zeros(2)
    inflation = 0.0
    for _ in range(_ITERATIONS):
        mx, my = pu + np.float32(d[0]), pv + np.float32(d[1])
        res = m - _sample(soft, mx, my)
        jac = np.column_stack([_sample(gx, mx, my), _sample(gy, mx, my)])
        if not inflation:  # the residuals' correlation, measured once: a shift barely moves it
            inflation = depth_inflation(u[use], v[use], res)
        s2 = float(res @ res) / max(len(res) - 2, 1) * inflation
        info = jac.T @ jac / max(s2, 1e-6)
        prec = info + np.linalg.inv(prior)
        # MAP step: minimise |res - J dd|^2 / s2 + |d + dd|^2 / prior
        rhs = jac.T @ res / max(s2, 1e-6) - np.linalg.inv(prior) @ d
        d = d + np.linalg.solve(prec, rhs)
        d = np.clip(d, -3.0 * prior_px - 1.0, 3.0 * prior_px + 1.0)
    # The residuals are largest exactly where the model's gradient is (mixed pixels at the walls),
    # so their spread is not the same everywhere: the sandwich (heteroscedasticity-consistent)
    # covariance of the shift, with the same inflation for neighbouring pixels' shared errors.
    a_inv = np.linalg.inv(jac.T @ jac + 1e-9 * np.eye(2))
    meat = (jac * (res**2)[:, None]).T @ jac * inflation
    lik = a_inv @ meat @ a_inv
    cov = np.linalg.inv(np.linalg.inv(lik + 1e-12 * np.eye(2)) + np.linalg.inv(prior))
    return Shift(d, cov, int(use.sum()))
