"""Motion of a ring while depth was taken, from the gray images before and after the depth step.

A two-step acquisition takes gray, then depth, then gray again (``DepthFrame.after``). If the body
moved in between (a breath), the gray edges place the ring where it was before the depth step and
the depth plane where it was during it, and nothing in either image alone shows it. The shift of
the ring between the two gray images brackets the motion. The pose then takes the ring's image
position half-way through the bracket, and states the rest as uncertainty: the depth step's
effective moment may be anywhere in the bracket, up to either end, so half the shift is the sigma
along it (uncertainty.py adds it). A ring that moved more than about half a millimetre is then
refused by the r95 gate, with the motion named in the reason.

What this cannot see: a motion that goes out and comes back within one acquisition (the peak of
a breath) leaves the two gray images alike. The tracker's frame-to-frame view is the check for
that; breath-hold, as in CT-guided puncture, avoids it.
"""

from __future__ import annotations

import cv2
import numpy as np

from ringlocd.pipeline.types import Box

PAD_PX = 8  # context around the ROI, so a shift of a few pixels keeps the ring inside the window
SMOOTH_PX = 1.0  # pre-smoothing: keeps the gradients' noise down, and the linearisation valid
STEPS = 6  # Gauss-Newton steps (they converge in 2-3 on a ring)


def context(roi: Box, shape: tuple[int, int]) -> Box:
    """The window ``roi_shift`` reads: ``roi`` with PAD_PX on every side, clipped to the image."""
    x, y, w, h = roi
    x0, y0 = max(x - PAD_PX, 0), max(y - PAD_PX, 0)
    x1, y1 = min(x + w + PAD_PX, shape[1]), min(y + h + PAD_PX, shape[0])
    return (x0, y0, x1 - x0, y1 - y0)


def roi_shift(before: np.ndarray, after: np.ndarray, roi: Box) -> tuple[float, float]:
    """Sub-pixel image shift (du, dv) of the ROI's content from ``before`` to ``after``.

    Phase correlation finds the shift to the nearest pixels; Gauss-Newton steps on the smoothed
    patches (Lucas-Kanade for a translation) refine it. Phase correlation alone weighs every
    frequency alike, so on a blurred ring its peak follows the noise; least squares weighs each
    pixel by its gradient, which is where the shift is seen.
    """
    x0, y0, w, h = context(roi, before.shape)
    x1, y1 = x0 + w, y0 + h
    a = cv2.GaussianBlur(before[y0:y1, x0:x1].astype(np.float32), (0, 0), SMOOTH_PX)
    b = cv2.GaussianBlur(after[y0:y1, x0:x1].astype(np.float32), (0, 0), SMOOTH_PX)
    window = cv2.createHanningWindow((x1 - x0, y1 - y0), cv2.CV_32F)
    (du, dv), _ = cv2.phaseCorrelate(a, b, window)
    d = np.array([du, dv])
    inner = (slice(PAD_PX, -PAD_PX), slice(PAD_PX, -PAD_PX))
    for _ in range(STEPS):
        m = np.array([[1, 0, d[0]], [0, 1, d[1]]], dtype=np.float32)  # samples after at x + d
        bw = cv2.warpAffine(
            b, m, (b.shape[1], b.shape[0]), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        )
        gy, gx = np.gradient(bw)
        gx, gy, e = gx[inner], gy[inner], (bw - a)[inner]
        hess = np.array([[np.sum(gx * gx), np.sum(gx * gy)], [np.sum(gx * gy), np.sum(gy * gy)]])
        if _condition(hess) > 1e8:
            break  # no texture to see a shift in
        step = -np.linalg.solve(hess, [np.sum(gx * e), np.sum(gy * e)])
        d = d + step
        if np.hypot(*step) < 1e-3:
            break
    return float(d[0]), float(d[1])


def _condition(h: np.ndarray) -> float:
    """The condition number of the symmetric 2x2 matrix ``h`` (a sum of outer products, so its
    eigenvalues are its singular values), in closed form: np.linalg.cond's SVD cost a tenth of
    the shift's time. In float64, whatever ``h`` is: the small eigenvalue is a difference that
    float32 (the images' sums) would lose near the limit. Infinite where ``h`` is singular or
    not finite."""
    a, b, d = float(h[0, 0]), float(h[0, 1]), float(h[1, 1])
    half_trace = 0.5 * (a + d)
    spread = float(np.hypot(0.5 * (a - d), b))
    low = half_trace - spread
    if not (low > 0 and np.isfinite(half_trace + spread)):
        return float("inf")
    return (half_trace + spread) / low
