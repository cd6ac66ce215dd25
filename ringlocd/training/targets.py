"""CenterNet training targets for one crop (numpy): heatmap, regression maps and masks."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ringlocd.pipeline.learned import STRIDE

MIN_SIGMA_CELLS = 0.6
SIGMA_PER_SIZE = 0.12  # Gaussian sigma, in cells, per cell of box size (geometric mean)
# Background around a sticker or an electrode weighs this much more: in 2D they are the rings'
# closest look-alikes, and a proposal on one costs a full 3D check before the gates refuse it.
LOOKALIKE_WEIGHT = 4.0
LOOKALIKE_RADIUS_CELLS = 2


@dataclass(frozen=True)
class Targets:
    """Maps on the (size/STRIDE)^2 output grid."""

    heat: np.ndarray  # (h, w) float32: 1 at ring centres, Gaussian around them
    weight: np.ndarray  # (h, w) float32: 0 inside ignored (cut) rings, else 1
    reg: np.ndarray  # (4, h, w) float32: offset x, y, log w, log h at centre cells
    reg_mask: np.ndarray  # (h, w) float32: 1 at centre cells


def encode(
    boxes: np.ndarray, ignore: np.ndarray, size: int, lookalikes: np.ndarray | None = None
) -> Targets:
    """Targets for boxes (x0, y0, x1, y1, pixel edges) on a ``size``-square crop."""
    g = size // STRIDE
    heat = np.zeros((g, g), np.float32)
    weight = np.ones((g, g), np.float32)
    r = LOOKALIKE_RADIUS_CELLS
    for u, v in lookalikes if lookalikes is not None else ():
        i, j = int(u / STRIDE), int(v / STRIDE)
        weight[max(j - r, 0) : j + r + 1, max(i - r, 0) : i + r + 1] = LOOKALIKE_WEIGHT
    reg = np.zeros((4, g, g), np.float32)
    reg_mask = np.zeros((g, g), np.float32)
    for x0, y0, x1, y1 in ignore:
        i0, j0 = int(np.floor(x0 / STRIDE)), int(np.floor(y0 / STRIDE))
        i1, j1 = int(np.ceil(x1 / STRIDE)), int(np.ceil(y1 / STRIDE))
        weight[max(j0, 0) : max(j1, 0), max(i0, 0) : max(i1, 0)] = 0.0
    yy, xx = np.mgrid[0:g, 0:g].astype(np.float32)
    for x0, y0, x1, y1 in boxes:
        cx, cy = (x0 + x1) / 2 / STRIDE, (y0 + y1) / 2 / STRIDE
        i, j = int(cx), int(cy)
        if not (0 <= i < g and 0 <= j < g):
            continue
        w, h = (x1 - x0) / STRIDE, (y1 - y0) / STRIDE
        sigma = max(MIN_SIGMA_CELLS, SIGMA_PER_SIZE * float(np.sqrt(w * h)))
        bump = np.exp(-((xx - i) ** 2 + (yy - j) ** 2) / (2 * sigma**2))
        np.maximum(heat, bump, out=heat)
        reg[:, j, i] = (cx - i, cy - j, np.log(w), np.log(h))
        reg_mask[j, i] = 1.0
        weight[j, i] = 1.0
    return Targets(heat, weight, reg, reg_mask)
