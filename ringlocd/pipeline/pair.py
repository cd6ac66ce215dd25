"""The ring's top plane from the IR pair itself, where a source delivers it (``DepthFrame.pair``).

A stereo matcher reports one disparity per pixel from a window around it. On the ring's top face,
an annulus 7 mm wide between two 3 mm steps, that window straddles the walls, and its sub-pixel
estimate locks toward whole pixels on a face that holds a single disparity; averaging frames
removes neither. Run on the simulator's IR pair, OpenCV's semi-global matcher leaves 0.1 px rms
there (drivers/sim/stereo.py), 0.24 mm at 400 mm and 0.55 mm at 600 mm, with no residual to show it
(Intrinsics.matching_bias_px states it instead).

The face is a plane, and a plane's disparity is exactly affine in the pixel: d(u, v) = a (u - u0) +
b (v - v0) + c. So the plane can be measured where the matcher measured it, on the images: warp the
right image by that disparity onto the left over the face's pixels only (clear of both walls by
the blur's reach) and move (a, b, c), with a gain and an offset for the two cameras' different
view of the dots, until the pair agrees (Gauss-Newton on the photometric residual, Lucas-Kanade
for an affine disparity). No window crosses a wall and the warp is continuous, so neither habit
applies. The same fit with the slopes held gives the skin's disparity through the hole, from
which the ring's height is measured as the matcher's depth cannot (its floor is pulled toward
the face).

The parameters' covariance comes from the residuals, inflated for the pixels that share one
error (the optics' blur and the pre-smoothing correlate neighbours: uncertainty.depth_inflation).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ringlocd.frames import Intrinsics
from ringlocd.geometry import RING
from ringlocd.pipeline.cloud import axis_distance, pixel_rays
from ringlocd.pipeline.fit import TUKEY_C, Plane, mad_scale
from ringlocd.pipeline.height import Height
from ringlocd.pipeline.uncertainty import depth_inflation

SMOOTH_PX = 0.7  # both images alike: it keeps the warp's linearisation valid over a dot
MARGIN_PX = 0.5  # beyond the blur's 2 sigma (2 % of the step left), half the pixel's own width
MIN_PIXELS = 60
MIN_FLOOR = 24  # the hole's skin: fewer pixels, and only one parameter moves there
ITERATIONS = 20
CONVERGED_PX = 1e-3
MAX_MOVE_PX = 2.0  # a fit that wanders this far from the matcher's plane has not found it
# A rectification off by more than this is not the calibration's; its depth is not to be used
# either (the matcher's windows then compare different rows), so the fit gives up.
MAX_ROWS_PX = 1.0
SEARCH_STEP_PX = 0.25  # the skin's search grid: finer than the dots' and the blur's reach
PAD_PX = 24  # the pair's windows reach this far past the ROI's (the face and its hole lie inside)
_H = 1e-4  # finite-difference step of the plane's parameters (px)


@dataclass(frozen=True)
class PairCrops:
    """One ring's windows of the IR pair (float32): the left one holds the ring, the right one
    the same rows where the ring's disparities put it; ``*_at`` are their (x, y) in the image."""

    left: np.ndarray
    left_at: tuple[int, int]
    right: np.ndarray
    right_at: tuple[int, int]

    @property
    def box(self) -> tuple[int, int, int, int]:
        """The left window as (x, y, w, h)."""
        return (*self.left_at, self.left.shape[1], self.left.shape[0])


def crops(
    pair: tuple[np.ndarray, np.ndarray],
    window: tuple[int, int, int, int],
    z_mm: np.ndarray,
    intr: Intrinsics,
) -> PairCrops | None:
    """The pair's windows for a ring in ``window`` whose depths are ``z_mm``: the right one wide
    enough for the disparities of those depths and a few pixels more. None without a baseline
    or depth."""
    if intr.baseline_mm <= 0 or len(z_mm) == 0:
        return None
    z_lo, z_hi = np.percentile(z_mm, [2.0, 98.0])
    d_hi = intr.fx * intr.baseline_mm / max(float(z_lo), 1.0) + MAX_MOVE_PX + 4
    d_lo = intr.fx * intr.baseline_mm / max(float(z_hi), 1.0) - MAX_MOVE_PX - 4
    height, width = pair[0].shape
    x, y = max(window[0] - PAD_PX, 0), max(window[1] - PAD_PX, 0)
    w = min(window[0] + window[2] + PAD_PX, width) - x
    h = min(window[1] + window[3] + PAD_PX, height) - y
    x0 = max(int(np.floor(x - d_hi)), 0)
    x1 = min(int(np.ceil(x + w - d_lo)), width)
    if x1 - x0 < 8:
        return None
    left = pair[0][y : y + h, x : x + w].astype(np.float32)
    right = pair[1][y : y + h, x0:x1].astype(np.float32)
    return PairCrops(_smoothed(left), (x, y), _smoothed(right), (x0, y))


@dataclass(frozen=True)
class PairFit:
    """An affine disparity d = a (u - u0) + b (v - v0) + c fitted on a pixel set, and its
    covariance (px^2 over a, b, c; a and b per px); ``pixels``, how many of the set it kept (an
    occluder's are left out); ``rows_px``, how far the right view's rows lay from the left's
    there (the rectification's local error, fitted or held)."""

    abc: np.ndarray
    cov: np.ndarray
    origin: tuple[float, float]
    pixels: int
    rows_px: float = 0.0


def _affine_of(plane: Plane, origin: tuple[float, float], intr: Intrinsics) -> np.ndarray:
    """(a, b, c) of ``plane``'s disparity about ``origin``: d = fx B (m . ray), m = -n / d."""
    m = -plane.normal / plane.d
    b_mm = intr.baseline_mm
    u0, v0 = origin
    a = b_mm * m[0]
    b = intr.fx / intr.fy * b_mm * m[1]
    c = a * (u0 - intr.cx) + b * (v0 - intr.cy) + intr.fx * b_mm * m[2]
    return np.array([a, b, c])


def plane_of(abc: np.ndarray, origin: tuple[float, float], intr: Intrinsics) -> Plane:
    """The 3-D plane (normal toward the camera) whose disparity is ``abc`` about ``origin``."""
    a, b, c = (float(x) for x in abc)
    b_mm = intr.baseline_mm
    u0, v0 = origin
    m = np.array(
        [
            a / b_mm,
            b * intr.fy / (intr.fx * b_mm),
            (c - a * (u0 - intr.cx) - b * (v0 - intr.cy)) / (intr.fx * b_mm),
        ]
    )
    size = float(np.linalg.norm(m))
    return Plane(-m / size, 1.0 / size, 0.0, 0)


def _smoothed(img: np.ndarray) -> np.ndarray:
    return np.asarray(cv2.GaussianBlur(img.astype(np.float32), (0, 0), SMOOTH_PX))


def fit_disparity(
    pair: PairCrops,
    us: np.ndarray,
    vs: np.ndarray,
    start: np.ndarray,
    origin: tuple[float, float],
    slopes_free: bool = True,
    min_pixels: int = MIN_PIXELS,
    search_px: tuple[float, float] | None = None,
    rows_px: float | None = None,
) -> PairFit | None:
    """Fit the affine disparity that maps the right window onto the left one at the image's
    integer pixels (us, vs), from ``start``; None where it does not converge near it. With
    ``slopes_free`` False only c moves (a face parallel to one already measured). With
    ``search_px`` (lo, hi) c is first searched on that range in SEARCH_STEP_PX steps, so the
    answer does not lean on where the search started.

    The right view's rows may lie off the left's (a real rectification's residual, a
    calibration a knock has moved): that offset is fitted too, or held at ``rows_px`` where
    given (the skin's few pixels, beside a face that measured it). Held at 0, a 0.2 px offset
    doubled a ring's r95 on the simulator's pair, and 0.4 px refused rings at 470 mm."""
    if len(us) < min_pixels:
        return None
    held = 0.0 if rows_px is None else rows_px
    right = pair.right
    gx, gy = np.gradient(right, axis=1), np.gradient(right, axis=0)
    (lx, ly), (rx, ry) = pair.left_at, pair.right_at
    target = pair.left[vs - ly, us - lx].astype(np.float64)
    du, dv = us - origin[0], vs - origin[1]
    if search_px is not None:
        start = _searched(right, target, us - rx, vs + held - ry, du, dv, start, search_px)
    p = np.array([*start, 1.0, 0.0, held])  # a, b, c, gain, offset, rows
    free = ([0, 1] if slopes_free else []) + [2, 3, 4] + ([5] if rows_px is None else [])
    res = np.zeros(len(us))
    jac = np.zeros((len(us), len(free)))
    # Tukey's weights, from each step's residuals: the pixels something else covers in either
    # view (a needle in the hole, nearer than the face by millimetres; a glint one camera sees)
    # leave the fit instead of inflating its sigma. With a sixth of a dotted window covered by
    # other dots at another disparity, least squares stated 0.040 px for an error of 0.019 px,
    # the weighted fit 0.002 px for 0.001 (tests/test_pair.py).
    for _ in range(ITERATIONS):
        d = p[0] * du + p[1] * dv + p[2]
        mx = (us - d - rx).astype(np.float32)[None, :]
        my = (vs + p[5] - ry).astype(np.float32)[None, :]
        warped, slope, drop = (
            cv2.remap(g, mx, my, cv2.INTER_CUBIC).ravel().astype(np.float64)
            for g in (right, gx, gy)
        )
        res = target - (p[3] * warped + p[4])
        # The prediction g R(u - d, v + e) + o moves by -g R_x per px of disparity and by
        # g R_y per px of rows.
        dd = -p[3] * slope
        full = np.column_stack([dd * du, dd * dv, dd, warped, np.ones_like(warped), p[3] * drop])
        jac = full[:, free]
        w = _tukey(res)
        step = _least_squares(jac * w[:, None], res * w)
        if step is None:
            return None
        p[free] = p[free] + step
        if abs(p[2] - start[2]) > MAX_MOVE_PX or abs(p[5]) > MAX_ROWS_PX:
            return None
        if not np.all(np.isfinite(p)):
            return None
        if all(abs(step[free.index(i)]) < CONVERGED_PX for i in (2, 5) if i in free):
            break
    else:
        return None
    u = _tukey_u(res)
    used = np.abs(u) < 1.0
    n = int(used.sum())
    if n < max(min_pixels, len(free) + 1):
        return None  # too few of its pixels are what it fitted
    psi = (res - float(np.median(res)))[used] * (1.0 - u[used] ** 2) ** 2
    cov_free = _m_covariance(jac[used], psi, u[used])
    if cov_free is None:
        return None
    cov_free = cov_free * depth_inflation(us[used].astype(float), vs[used].astype(float), psi)
    cov = np.zeros((3, 3))
    k = [free.index(i) for i in (0, 1, 2) if i in free]
    idx = [i for i in (0, 1, 2) if i in free]
    cov[np.ix_(idx, idx)] = cov_free[np.ix_(k, k)]
    return PairFit(p[:3].copy(), cov, origin, n, float(p[5]))


def _tukey_u(res: np.ndarray) -> np.ndarray:
    """``res`` about their median, in units of TUKEY_C robust sigmas (Tukey's cut at 1). About
    the median, not 0: before the gain and the offset settle, the two views' levels differ."""
    return np.asarray((res - float(np.median(res))) / (TUKEY_C * max(mad_scale(res), 1e-6)))


def _tukey(res: np.ndarray) -> np.ndarray:
    """Square roots of Tukey's biweights of ``res`` (a weighted least-squares step multiplies
    its rows by them); 0 beyond the cut."""
    u = _tukey_u(res)
    return np.where(np.abs(u) < 1.0, 1.0 - u * u, 0.0)


def _m_covariance(jac: np.ndarray, psi: np.ndarray, u: np.ndarray) -> np.ndarray | None:
    """The M-estimate's covariance from the kept pixels' Jacobian, Tukey's psi of their
    residuals and their scaled residuals ``u`` (Huber's): sum(psi^2) / (n - p) over
    (mean psi')^2, times inv(J' J). Where nothing is amiss it is least squares' own s^2 inv(J' J)
    within Tukey's 5 % loss of efficiency (the weighted fit's s^2 inv(J' W J) understates it
    by about 7 % on Gaussian residuals). None where it is singular."""
    n, k = jac.shape
    slope = float(np.mean((1.0 - u * u) * (1.0 - 5.0 * u * u)))
    if n <= k or slope <= 0.0:
        return None
    try:
        info = np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        return None
    return np.asarray(info * float(psi @ psi) / (n - k) / slope**2)


def _least_squares(jac: np.ndarray, res: np.ndarray) -> np.ndarray | None:
    """The Gauss-Newton step of ``jac`` for ``res`` by its normal equations (a few columns over
    hundreds of pixels: solving them is a tenth of an SVD's cost per step); None where they are
    singular (a window without texture)."""
    try:
        return np.asarray(np.linalg.solve(jac.T @ jac, jac.T @ res))
    except np.linalg.LinAlgError:
        return None


def _searched(
    right: np.ndarray,
    target: np.ndarray,
    ur: np.ndarray,
    vr: np.ndarray,
    du: np.ndarray,
    dv: np.ndarray,
    start: np.ndarray,
    search: tuple[float, float],
) -> np.ndarray:
    """``start`` with c moved to where, on the grid over ``search``, the warped right window
    (its gain and offset fitted) best matches ``target``."""
    best, best_c = np.inf, float(start[2])
    for c in np.arange(search[0], search[1] + 1e-9, SEARCH_STEP_PX):
        d = start[0] * du + start[1] * dv + c
        mx, my = (ur - d).astype(np.float32)[None, :], vr.astype(np.float32)[None, :]
        warped = cv2.remap(right, mx, my, cv2.INTER_CUBIC).ravel().astype(np.float64)
        # The best gain and offset of the warped window, in closed form: the cost left is the
        # target's variance not explained by its correlation with the warped window.
        w, t = warped - warped.mean(), target - target.mean()
        ww = float(w @ w)
        cost = float(t @ t) - (float(w @ t) ** 2 / ww if ww > 0 else 0.0)
        if cost < best:
            best, best_c = cost, float(c)
    return np.array([start[0], start[1], best_c])


def _box_rays(box: tuple, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every pixel (u, v) of ``box`` and its ray."""
    x, y, w, h = box
    vv, uu = np.mgrid[y : y + h, x : x + w]
    us, vs = uu.ravel(), vv.ravel()
    return us, vs, pixel_rays(us.astype(float), vs.astype(float), intr)


def _around(box: tuple, plane: Plane, at: np.ndarray, r_mm: float, intr: Intrinsics) -> tuple:
    """The part of ``box`` that can see a point of ``plane`` within ``r_mm`` of the axis through
    ``at`` along the plane's normal (a ring's face or its hole, a few hundred of the window's
    tens of thousands of pixels): those points lie within r_mm of the axis's foot on the plane,
    and a point within r of p (depth z) projects within f r (1 + |p_x| / z) / (z - r) of it
    across (and likewise down). Its pixels keep their order, so a fit on them is unchanged."""
    foot = at - float(plane.signed_distance(at[None, :])[0]) * plane.normal
    z = float(foot[2]) - r_mm
    if z <= 1.0:
        return box
    u, v = intr.project(foot[None, :])[0]
    half_u = intr.fx * r_mm * (1.0 + abs(float(foot[0])) / float(foot[2])) / z + 1.0
    half_v = intr.fy * r_mm * (1.0 + abs(float(foot[1])) / float(foot[2])) / z + 1.0
    x, y, w, h = box
    x0, x1 = max(x, int(np.floor(u - half_u))), min(x + w, int(np.ceil(u + half_u)) + 1)
    y0, y1 = max(y, int(np.floor(v - half_v))), min(y + h, int(np.ceil(v + half_v)) + 1)
    return (x0, y0, max(x1 - x0, 0), max(y1 - y0, 0))


def _band(
    plane: Plane, centre: np.ndarray, intr: Intrinsics, r_lo: float, r_hi: float, box: tuple
) -> tuple[np.ndarray, np.ndarray]:
    """The pixels of ``box`` whose ray meets ``plane`` between radii r_lo and r_hi (mm) of
    ``centre``."""
    us, vs, rays = _box_rays(_around(box, plane, centre, r_hi, intr), intr)
    r = axis_distance(plane.intersect(rays), plane.normal, centre)
    keep = (r > r_lo) & (r < r_hi)
    return us[keep], vs[keep]


def _skin_seen(
    top: Plane, centre: np.ndarray, intr: Intrinsics, margin: float, box: tuple
) -> tuple[np.ndarray, np.ndarray]:
    """The pixels of ``box`` that see the skin through the ring's hole (3 mm behind the top face
    ``top``, whose centre is ``centre``) from both cameras: each camera's line of sight to that
    skin point must cross the top face's plane inside the hole clear of the ceramic by
    ``margin`` (mm), so neither the walls nor, at a tilt, the ring itself stand in the way, and
    no blurred edge of the ceramic reaches the pixel.

    Only the hole: the skin around the ring, which the depth's own height falls back to at steep
    tilts, read heights 2.0-5.4 mm on the pair at a stated sigma of 0.1-0.3 mm (ring captures of
    the robustness bench's scenes at 430-590 mm, with and without the surround): whether that
    skin lies parallel to the face 3 mm below it, or the surround's dim dots or the skin's own
    shape moved it, the fit cannot tell, and its sigma does not say. Under the hole the skin is
    the entry point's own, and there it read 2.8-3.5 mm."""
    floor = Plane(top.normal, top.d + RING.height_mm, 0.0, 0)
    below = centre - RING.height_mm * top.normal
    us, vs, rays = _box_rays(_around(box, floor, below, RING.hole_radius_mm, intr), intr)
    skin = floor.intersect(rays)

    def radius(points: np.ndarray, at: np.ndarray) -> np.ndarray:
        return axis_distance(points, top.normal, at)

    right = np.array([intr.baseline_mm, 0.0, 0.0])
    to_skin = skin - right
    t = -(top.normal @ right + top.d) / (to_skin @ top.normal)
    keep = radius(skin, below) < RING.hole_radius_mm - margin
    for crossing in (top.intersect(rays), right + to_skin * t[:, None]):
        keep &= radius(crossing, centre) < RING.hole_radius_mm - margin
    return us[keep], vs[keep]


@dataclass(frozen=True)
class PairPlane:
    """The top plane measured on the IR pair, with its offset's variance along the normal (mm^2)
    and its tilt's covariance about ``basis`` (rad^2), and the ring's height above the skin
    (through the hole, with its sigma; None where it shows too little of the skin), and the
    right view's rows offset the face's fit found (px)."""

    plane: Plane
    offset_var: float
    tilt_cov: np.ndarray
    height: Height | None
    rows_px: float = 0.0


def _plane_cov(
    fit: PairFit, centre: np.ndarray, basis: tuple[np.ndarray, np.ndarray], intr: Intrinsics
) -> tuple[float, np.ndarray]:
    """The fit's covariance carried onto the plane's offset at ``centre``'s ray and its tilt."""
    e1, e2 = basis
    ray = centre / np.linalg.norm(centre)
    ref = plane_of(fit.abc, fit.origin, intr)
    out = []
    for i in range(3):
        step = np.zeros(3)
        step[i] = _H
        p = plane_of(fit.abc + step, fit.origin, intr)
        hit = ray * (-p.d / float(ray @ p.normal))
        offset = float(ref.normal @ hit + ref.d)  # how far the moved plane lies off the fitted
        out.append([offset / _H, float(p.normal @ e1) / _H, float(p.normal @ e2) / _H])
    jac = np.array(out).T  # rows: offset, tilt about e1, tilt about e2
    base = np.array([0.0, float(ref.normal @ e1), float(ref.normal @ e2)])
    jac[1:, :] -= base[1:, None] / _H
    cov = jac @ fit.cov @ jac.T
    return float(cov[0, 0]), cov[1:, 1:]


def top_from_pair(
    pair: PairCrops,
    plane: Plane,
    centre: np.ndarray,
    blur_px: float,
    basis: tuple[np.ndarray, np.ndarray],
    intr: Intrinsics,
) -> PairPlane | None:
    """The top plane from the IR pair, started from the depth's ``plane`` about the gray edges'
    ``centre`` (mm), over the face's pixels in the pair's left window, clear of the walls by
    the blur's reach (``blur_px``, the rim's own); None where the source's baseline is not
    known or the fit does not converge. Whether the height it states decides the height check
    is the gate's to say, from its sigma (gate.height_decides)."""
    if intr.baseline_mm <= 0:
        return None
    z = float(centre[2])
    margin = (2.0 * float(np.hypot(blur_px, SMOOTH_PX)) + MARGIN_PX) * z / intr.fx  # both blurs
    box = pair.box
    us, vs = _band(
        plane, centre, intr, RING.hole_radius_mm + margin, RING.outer_radius_mm - margin, box
    )
    if len(us) < MIN_PIXELS:
        return None
    origin = (float(us.mean()), float(vs.mean()))
    fit = fit_disparity(pair, us, vs, _affine_of(plane, origin, intr), origin)
    if fit is None:
        return None
    top = plane_of(fit.abc, origin, intr)
    offset_var, tilt_cov = _plane_cov(fit, centre, basis, intr)
    on_top = top.intersect((centre / centre[2])[None, :])[0]
    height = _height(pair, top, fit, on_top, margin, intr, offset_var)
    return PairPlane(top, offset_var, tilt_cov, height, fit.rows_px)


def _height(
    pair: PairCrops,
    top: Plane,
    fit: PairFit,
    centre: np.ndarray,
    margin: float,
    intr: Intrinsics,
    offset_var: float,
) -> Height | None:
    """The top face's height above the skin seen through the hole (_skin_seen), from the skin's
    disparity fitted parallel to the face, with its sigma (the skin's fit and the face's offset
    variance ``offset_var``) and on how many pixels; None where the fit does not converge."""
    floor = Plane(top.normal, top.d + RING.height_mm, 0.0, 0)  # parallel, 3 mm behind
    below = centre - RING.height_mm * top.normal
    origin = fit.origin
    # Searched from the face itself (0 mm) to twice the ring's height, so a flat look-alike
    # finds its 0 and nothing is started at the answer a ring would give.
    top_c = float(_affine_of(top, origin, intr)[2])
    deep = Plane(top.normal, top.d + 2 * RING.height_mm, 0.0, 0)
    twice = float(_affine_of(deep, origin, intr)[2])
    search = (min(top_c, twice), max(top_c, twice))
    us, vs = _skin_seen(top, centre, intr, margin, pair.box)
    start = _affine_of(floor, origin, intr)
    skin = fit_disparity(
        pair, us, vs, start, origin, False, MIN_FLOOR, search_px=search, rows_px=fit.rows_px
    )
    if skin is None:
        return None
    seen = plane_of(skin.abc, origin, intr)
    at = below / np.linalg.norm(below)
    hit = at * (-seen.d / float(at @ seen.normal))
    skin_sd = float(np.sqrt(skin.cov[2, 2])) * float(below[2]) ** 2 / (intr.fx * intr.baseline_mm)
    # The height is the skin's depth less the face's: both fits' errors are in it.
    sd = float(np.hypot(skin_sd, np.sqrt(offset_var)))
    return Height(float(-(top.normal @ hit + top.d)), sd, "pair", skin.pixels)
