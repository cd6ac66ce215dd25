"""Sub-pixel edges of the white ring in the gray image.

Depth pixels are 0.45 mm apart at 400 mm and noisy; the ring's white rim against the skin (or the
black surround) is a sharp, high-contrast edge, so the gray image locates the lateral centre far
better. Along the normal of an initial ellipse we sample the blurred intensity profile at 1/4 px
steps, take the position of the strongest gradient of the expected sign, and refine it with a
parabola through the three samples around the peak.
"""

from __future__ import annotations

import cv2
import numpy as np

from ringlocd.pipeline.mask import Ellipse

SAMPLES = 192  # points per ellipse
STEP_PX = 0.25
PRE_BLUR_PX = 1.0  # sigma: stabilises the derivative without moving a straight edge


def prepare(gray: np.ndarray, window: tuple[int, int, int, int], speckle: bool) -> np.ndarray:
    """Float copy of the window, median-filtered first in oneshot (speckle dots), then blurred."""
    x, y, w, h = window
    patch = gray[y : y + h, x : x + w]
    if speckle:
        patch = cv2.medianBlur(patch, 5)
    return cv2.GaussianBlur(patch.astype(np.float32), (0, 0), PRE_BLUR_PX)


def edge_points(
    patch: np.ndarray, origin: tuple[int, int], ellipse: Ellipse, polarity: int, half_len_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel edge points near ``ellipse`` (full-image px) and their gradient strengths.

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
    g0, g1, g2 = grad[rows, k - 1], grad[rows, k], grad[rows, k + 1]
    denom = g0 - 2 * g1 + g2
    delta = np.where(np.abs(denom) > 1e-12, 0.5 * (g0 - g2) / np.where(denom == 0, 1, denom), 0.0)
    delta = np.clip(delta, -0.5, 0.5)
    along = offs[k] + delta * STEP_PX
    edges = pts + along[:, None] * normals
    strong = g1 > 0.35 * np.median(g1[inner]) if inner.any() else np.zeros_like(inner)
    keep = inner & strong
    return edges[keep], g1[keep]
