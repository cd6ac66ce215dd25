"""Stage 4, cloud: back-project masked depth pixels to an ROI point cloud in the camera frame."""

from __future__ import annotations

import numpy as np

from ringlocd.frames import Intrinsics
from ringlocd.pipeline.numeric import norms


def back_project(u: np.ndarray, v: np.ndarray, z_mm: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """(N, 3) points in mm for pixels (u, v) at depth z (x right, y down, z forward)."""
    x = (u - intr.cx) / intr.fx * z_mm
    y = (v - intr.cy) / intr.fy * z_mm
    return np.column_stack([x, y, z_mm])


def pixel_rays(u: np.ndarray, v: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """(N, 3) ray directions (z = 1) through pixels (u, v)."""
    return np.column_stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)])


def axis_distance(points: np.ndarray, axis: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Distance (mm) of each point (N, 3) from the line through ``centre`` along the unit
    ``axis`` (a ring's axis: its plane's normal)."""
    rel = points - centre
    return norms(rel - np.outer(rel @ axis, axis), axis=1)
