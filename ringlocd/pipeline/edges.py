"""Sub-pixel edges of the white ring in the gray image.

Depth pixels are 0.45 mm apart at 400 mm and noisy; the ring's white rim against the skin (or the
black surround) is a sharp, high-contrast edge, so the gray image locates the lateral centre far
better. Along the normal of an initial ellipse we sample the blurred intensity profile at 1/4 px
steps, find the strongest gradient of the expected sign, and take the first moment of the
gradient bump around it.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from ringlocd.pipeline.mask import Ellipse, despeckle
from ringlocd.pipeline.numeric import median

SAMPLES = 192  # points per ellipse
STEP_PX = 0.25
PRE_BLUR_PX = 1.0  # sigma: stabilises the derivative without moving a straight edge


def prepare(
    gray: np.ndarray, window: tuple[int, int, int, int], despeckle_px: int | None
) -> np.ndarray:
    """Float copy of the window, blurred; in oneshot (``despeckle_px``: the disc, mask.py's
    despeckle_disc_px) the projector's dots are taken off first."""
    x, y, w, h = window
    patch = gray[y : y + h, x : x + w]
    if despeckle_px is not None:
        patch = despeckle(patch, despeckle_px)
    return cv2.GaussianBlur(patch.astype(np.float32), (0, 0), PRE_BLUR_PX)


def edge_points(
    patch: np.ndarray, origin: tuple[int, int], ellipse: Ellipse, polarity: int, half_len_px: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sub-pixel edge points near ``ellipse`` (full-image px), their gradient strengths, and the
    blur sigma (px) each profile shows.

    The blur is the width of the gradient around its peak (``profile_moments``): a blurred step's
    gradient is the PSF's line spread. It includes PRE_BLUR_PX, as the positions do.

    ``polarity`` is +1 where intensity rises going outward (the hole's edge) and -1 where it falls
    (the rim against the darker skin). Profiles whose peak sits at the end of the search, or whose
    gradient is weak, are dropped.
    """
    pts, normals = ellipse.points(SAMPLES)
    offs = np.arange(-half_len_px, half_len_px + STEP_PX / 2, STEP_PX)
    coords = pts[:, None, :] + offs[None, :, None] * normals[:, None, :] - np.array(origin)
    map_x = coords[..., 0].astype(np.float32)
    map_y = coords[..., 1].astype(np.float32)
    profile = cv2.remap(patch, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    grad = polarity * np.gradient(profile.astype(np.float64), STEP_PX, axis=1)
    k = np.argmax(grad, axis=1)
    rows = np.arange(len(k))
    inner = (k > 0) & (k < len(offs) - 1)
    k = np.clip(k, 1, len(offs) - 2)
    g1 = grad[rows, k]
    strong = g1 > 0.35 * median(g1[inner]) if inner.any() else np.zeros_like(inner)
    keep = inner & strong
    # The bump's first moment, not its peak: a shaded rounded edge or a defocus disc makes the
    # bump lopsided or flat-topped, and the moment stays where the step's area puts it, which is
    # what fillet.py models (the peak moved up to 0.3 mm from it on mixed imaging).
    moment, sigma = profile_moments(grad, k, STEP_PX)
    along = offs[0] + moment
    if keep.any():
        along = apart_from_neighbours(offs, grad, along, float(median(sigma[keep])))
    edges = pts + along[:, None] * normals
    return edges[keep], g1[keep], sigma[keep]


# An opposite lobe this strong (of the edge's own) is fitted; the fit is kept where the opposite
# step it finds is at least NEIGHBOUR_STEP of the edge's (noise alone makes lobes of 0.15 at noise
# x3, but no step; an overlapping real one shows a lobe smaller than its step).
NEIGHBOUR_SHARE = 0.15
NEIGHBOUR_STEP = 0.25
_NEIGHBOUR_REACH = 4.0  # sigmas: an opposite edge farther off moves the peak by < 0.01 sigma
_MAX_MOVE_PX = 1.5


def apart_from_neighbours(
    offs: np.ndarray, grad: np.ndarray, peak: np.ndarray, sigma: float
) -> np.ndarray:
    """The edge positions along each profile with the pull of a nearby opposite edge undone.

    A thin dark band between the ring and brighter skin (a narrow black surround, or the sliver
    of it a tilt leaves beyond the far rim) puts a rising step within a blur width of the falling
    one. Their blurred gradients overlap, and the falling edge's peak moves away from the rising
    one by up to one sigma: 0.2-0.4 px at a sigma of 1.3 px (measured on the simulator as a
    0.2 mm centre shift toward the camera, inside no stated r95). Where such an opposite lobe
    exists, the gradient is fitted as two Gaussian lobes of one common width, A1 g(x - x0) -
    A2 g(x - x1), by damped Gauss-Newton over every such profile at once, and x0 is the edge.
    Profiles without one, or whose fit does not settle within _MAX_MOVE_PX on an opposite step
    of at least NEIGHBOUR_STEP, keep the position they came with (``peak``: the bump's moment).
    """
    rows = np.arange(len(peak))
    near = np.abs(offs[None, :] - peak[:, None]) <= _NEIGHBOUR_REACH * sigma
    opposite = np.where(near & (grad < 0), -grad, 0.0)
    j = np.argmax(opposite, axis=1)
    main = grad[rows, np.clip(np.searchsorted(offs, peak), 0, len(offs) - 1)]
    has = opposite[rows, j] > NEIGHBOUR_SHARE * np.maximum(main, 1e-12)
    if not has.any():
        return peak
    sel = np.flatnonzero(has)
    x = offs[None, :]
    g = grad[sel]
    p = np.column_stack(
        [main[sel], peak[sel], opposite[sel, j[sel]], offs[j[sel]], np.full(len(sel), sigma)]
    )
    for _ in range(20):  # lobes a sigma apart converge slowly
        p = p + _lobe_step(x, g, p, 1e-3)
        p[:, 4] = np.clip(p[:, 4], 0.3, 4.0)
    out = peak.copy()
    ok = (
        np.isfinite(p).all(axis=1)
        & (np.abs(p[:, 1] - peak[sel]) <= _MAX_MOVE_PX)
        & (p[:, 2] >= NEIGHBOUR_STEP * p[:, 0])
    )
    out[sel[ok]] = p[ok, 1]
    return out


def _lobe_step(x: np.ndarray, g: np.ndarray, p: np.ndarray, lam: float) -> np.ndarray:
    """One damped Gauss-Newton step of the two-lobe fit (parameters A1, x0, A2, x1, sigma per
    row), over the samples within 3 sigma of either lobe."""
    a1, x0, a2, x1, s = (p[:, i : i + 1] for i in range(5))
    lo, hi = np.minimum(x0, x1) - 3 * s, np.maximum(x0, x1) + 3 * s
    inside = (x >= lo) & (x <= hi)
    # Only the samples inside some row's window count; the rest (much of a long search)
    # would add zeros, so they are cut off before the work instead of weighted out after it.
    cols = np.flatnonzero(inside.any(axis=0))
    if cols.size == 0:
        return np.zeros_like(p)
    cut = slice(cols[0], cols[-1] + 1)
    x, g, w = x[:, cut], g[:, cut], inside[:, cut].astype(float)
    e1 = np.exp(-0.5 * ((x - x0) / s) ** 2)
    e2 = np.exp(-0.5 * ((x - x1) / s) ** 2)
    res = g - (a1 * e1 - a2 * e2)
    jac = np.stack(
        [
            e1,
            a1 * e1 * (x - x0) / s**2,
            -e2,
            -a2 * e2 * (x - x1) / s**2,
            (a1 * e1 * (x - x0) ** 2 - a2 * e2 * (x - x1) ** 2) / s**3,
        ],
        axis=2,
    )
    jwt = (jac * w[:, :, None]).transpose(0, 2, 1)  # batched matmuls: einsum's loop was slow
    jtj = jwt @ jac
    jtr = (jwt @ res[:, :, None])[:, :, 0]
    damp = lam * np.einsum("rii->ri", jtj)[:, :, None] * np.eye(5)[None] + 1e-12 * np.eye(5)[None]
    try:
        return np.asarray(np.linalg.solve(jtj + damp, jtr[:, :, None])[:, :, 0])
    except np.linalg.LinAlgError:
        return np.zeros_like(p)


def side_levels(
    patch: np.ndarray, origin: tuple[int, int], ellipse: Ellipse, inner_px: float, outer_px: float
) -> tuple[float, float]:
    """The median brightness ``inner_px`` inside ``ellipse`` and ``outer_px`` outside it: the
    two sides of an edge, away from its blur."""
    pts, normals = ellipse.points(SAMPLES)
    sides = []
    for off in (-inner_px, outer_px):
        at = (pts + off * normals - np.array(origin)).astype(np.float32)
        vals = cv2.remap(
            patch, at[:, :1], at[:, 1:], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        sides.append(float(median(vals)))
    return sides[0], sides[1]


WIDTH_CUT = 0.2  # the gradient is measured down to this fraction of its peak
# A Gaussian cut at WIDTH_CUT of its peak keeps |x| < 1.794 s, whose second moment is
# s^2 (1 - 2 * 1.794 phi(1.794) / (2 Phi(1.794) - 1)) = 0.6916 s^2.
_CUT_MOMENT = 0.6916


def profile_moments(
    grad: np.ndarray, peak: np.ndarray, step: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per row, the first moment of the gradient bump around index ``peak`` (its distance from
    the row's first sample) and its sigma: the second moment, corrected for the cut, both over
    the contiguous stretch above WIDTH_CUT of the peak. Robust to the piecewise-linear
    interpolation that makes a three-point curvature meaningless. A search too short for the
    whole bump cuts the moment short toward its middle, so the searches are made long enough
    for the widest blur measured (refine._find_edges)."""
    rows = np.arange(len(peak))
    n = grad.shape[1]
    above = grad > (WIDTH_CUT * grad[rows, peak])[:, None]
    idx = np.arange(n)[None, :]
    # The stretch runs from just after the last sample below the cut left of the peak to just
    # before the first one right of it (none: the profile's end).
    right_below = ~above & (idx > peak[:, None])
    right = np.where(right_below.any(axis=1), np.argmax(right_below, axis=1), n)
    left_below = ~above & (idx < peak[:, None])
    left = np.where(left_below.any(axis=1), n - 1 - np.argmax(left_below[:, ::-1], axis=1), -1)
    run = (idx > left[:, None]) & (idx < right[:, None]) & above[rows, peak][:, None]
    w = np.where(run, grad, 0.0)
    x = np.arange(n) * step
    mass = np.maximum(w.sum(axis=1), 1e-12)
    mean = (w * x).sum(axis=1) / mass
    var = (w * (x - mean[:, None]) ** 2).sum(axis=1) / mass
    return np.asarray(mean), np.asarray(np.sqrt(np.maximum(var, 0.0) / _CUT_MOMENT))


def _i0e(x: np.ndarray) -> np.ndarray:
    """exp(-x) I0(x) for x >= 0: numpy's i0 below 50, the asymptotic series above (numpy's i0 is
    slow, and most of a large disc's arguments are above)."""
    out = np.empty_like(x)
    small = x < 50.0
    out[small] = np.i0(x[small]) * np.exp(-x[small])
    big = x[~small]
    out[~small] = (1 + 1 / (8 * big) + 9 / (128 * big**2)) / np.sqrt(2 * np.pi * big)
    return out


def _disc_profile(radius: float, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Radial gradient of a uniform disc of ``radius`` blurred by a unit Gaussian, around its rim:
    (rho, dI/drho), sampled every ``step``.

    I(rho) = integral over r in [0, R] of r exp(-(r - rho)^2 / 2) i0e(r rho) dr, the exact radial
    profile of a blurred disc (i0e keeps the Bessel term finite).
    """
    rho = np.arange(max(radius - 4.0, 0.05), radius + 4.0, step)
    # Only r within 5 sigma of some rho adds to the gradient there; the rest of the disc adds a
    # constant. Steps of sigma / 12 keep the peak exact to ~0.01 sigma.
    r = np.linspace(max(radius - 9.0, 0.0), radius, 108)
    dr = r[1] - r[0]
    kern = r[None, :] * np.exp(-((r[None, :] - rho[:, None]) ** 2) / 2.0)
    # Trapezoid weights: the disc's sharp edge is an end point of the integral.
    weights = np.full(len(r), dr)
    weights[[0, -1]] = dr / 2
    inten = (kern * _i0e(r[None, :] * rho[:, None])) @ weights
    return rho, -np.gradient(inten, rho)


# The model is scale-free: a disc of radius R blurred by sigma is the unit-sigma disc of radius
# R / sigma, magnified sigma times. So it is tabulated once per process over x = R / sigma, on a
# log grid (the hole at 700 mm under a 4 px blur is x ~ 1.3; the rim at 250 mm under 0.3 px,
# x ~ 120), instead of computed for every ring (it was half of the fit stage's time).
_TABLE_X = (1.0, 400.0)
_TABLE_POINTS = 160
_TABLE_STEP = 1.0 / 16.0  # of sigma: finer than edge_points samples any blur it can measure


@lru_cache(maxsize=1)
def _disc_table() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """log(R / sigma), the gradient peak's offset from R, and the blur sigma that the profile's
    width shows, both in units of sigma, over the grid above."""
    x = np.geomspace(*_TABLE_X, _TABLE_POINTS)
    offsets, widths = np.empty_like(x), np.empty_like(x)
    for i, radius in enumerate(x):
        rho, g = _disc_profile(float(radius), _TABLE_STEP)
        k = int(np.clip(np.argmax(g), 1, len(g) - 2))
        moment, width = profile_moments(g[None, :], np.array([k]), _TABLE_STEP)
        offsets[i] = rho[0] + moment[0] - radius
        widths[i] = width[0]
    return np.log(x), offsets, widths


def _disc_edge(radius_px: float, sigma_px: float) -> tuple[float, float]:
    """Where the gradient peak of a disc of ``radius_px`` blurred by ``sigma_px`` sits (offset
    from its radius, px, negative: inward) and the blur sigma its curvature shows, as
    ``edge_points`` measures them. Outside the table's range the nearest end holds (beyond
    R / sigma = 400 the offset is under 0.002 sigma)."""
    log_x, offsets, widths = _disc_table()
    u = np.log(max(radius_px, 1e-6) / sigma_px)
    return (
        float(np.interp(u, log_x, offsets)) * sigma_px,
        float(np.interp(u, log_x, widths)) * sigma_px,
    )


def unblur_radii(
    radii_px: tuple[float, float], sigma_seen_px: float
) -> tuple[tuple[float, float], float]:
    """True (rim, hole) radii in px from the measured ones, and the true blur sigma.

    A blurred circle's gradient peak sits inside the circle, by about s^2 / 2R (more for a small
    hole), for the rim and the hole alike, and a curved edge looks sharper than the PSF is. Both
    are undone with the exact blurred-disc model (_disc_profile), by fixed-point iteration from
    the sigma seen on the rim, whose curvature biases it least.
    """
    rim, hole = radii_px
    sigma = max(sigma_seen_px, 0.3)
    for _ in range(3):
        off_rim, seen = _disc_edge(rim, sigma)
        sigma = max(sigma * sigma_seen_px / max(seen, 1e-6), 0.3)
        rim = radii_px[0] - off_rim
        hole = radii_px[1] - _disc_edge(hole, sigma)[0]
    return (rim, hole), sigma
