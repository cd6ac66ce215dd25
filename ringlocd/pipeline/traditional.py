"""The paper's traditional method (section 2.1), kept as the paper describes it for the baseline.

A least-squares 2D circle is fitted to the blob's contour (the formula of section 2.1), and its
centre pixel is mapped through the depth map: the 3D point is that pixel back-projected at its own
depth value. No sub-pixel edges, no plane, no perspective correction, no 3D gates: if the centre
pixel has no depth, recognition fails, which is how the paper's 3 failures in 17 arise.
"""

from __future__ import annotations

import numpy as np

from ringlocd.frames import Intrinsics
from ringlocd.pipeline.cloud import back_project
from ringlocd.pipeline.mask import Blob
from ringlocd.pipeline.types import Rejection, RingPose


def circle_lsq(points: np.ndarray) -> tuple[float, float, float]:
    """Kasa's algebraic least-squares circle (uc, vc, r) through (N, 2) points."""
    x, y = points[:, 0].astype(float), points[:, 1].astype(float)
    a = np.column_stack([2 * x, 2 * y, np.ones_like(x)])
    sol, *_ = np.linalg.lstsq(a, x * x + y * y, rcond=None)
    uc, vc, c = sol
    return float(uc), float(vc), float(np.sqrt(max(c + uc * uc + vc * vc, 0.0)))


def locate_traditional(blob: Blob, depth: np.ndarray, intr: Intrinsics) -> RingPose | Rejection:
    """The traditional estimate for one blob, or a rejection when the centre has no depth."""
    uc, vc, r = circle_lsq(blob.contour.reshape(-1, 2))
    u, v = round(uc), round(vc)
    if not (0 <= u < depth.shape[1] and 0 <= v < depth.shape[0]):
        return Rejection("circle centre outside the image", blob.roi)
    raw = int(depth[v, u])
    if raw == 0:
        return Rejection("recognition failed: no depth at the circle centre", blob.roi)
    z = raw * intr.mm_per_unit()
    p = back_project(np.array([float(u)]), np.array([float(v)]), np.array([z]), intr)[0]
    quality = {"method": "traditional", "circle_radius_px": round(r, 3), "points": 1}
    return RingPose((float(p[0]), float(p[1]), float(p[2])), None, None, quality, blob.roi)
