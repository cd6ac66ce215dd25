"""Where a rounded top edge puts the gray edge: the fillet's shift of each edge point.

The ceramic's top edges are rounded (``RING.fillet_mm``). Lit by the IR flood at the camera, a
matte surface is as bright as the cosine between its normal and the line of sight, so the rounded
strip darkens from the top face's brightness to nothing where the line of sight grazes it. The
gradient the edge search finds sits where that dark strip's *area* puts the step (a blur wider
than the strip keeps the gradient's first moment, and the strip is under 1 px at 400 mm), and that
is inside the ceramic, by an amount that depends on the angle of view at each point:

- seen straight down, both edges move into the ceramic by (1 - pi/4) f = 0.215 f (a fillet of
  radius f): the rim looks smaller and the hole larger, and the centre does not move;
- at a tilt theta, the far side of the rim and the near side of the hole (the stretches kept,
  refine._hidden_wall) move further in, up to ~0.7 f at 45 degrees, while the opposite sides move
  less or out. So the concentric fit's centre moves toward the camera, by up to 0.26 mm at 45
  degrees and f = 0.5 mm: as large as every other error of a good pose together.

The model, per edge point, in the plane through the ring's axis and that point (units of f,
radial coordinate x from the sharp edge, positive into the void; k = tan(theta) cos(phi), the
slope of the line of sight in that plane, positive where the edge faces the camera):

- the arc at angle a from the top face sits at x = -1 + sin a, 1 - cos a below the top, and seen
  along the line of sight it lands on the top plane at x_p(a) = -1 + sin a + k (1 - cos a);
- its brightness relative to the top face is b(a) = cos a + k sin a, which is exactly dx_p/da;
- the strip ends where b = 0 (the silhouette, tan A = -1 / k) or at a = pi/2 (then the wall
  follows; refine leaves out the points where the wall would show);
- beyond it lies a background of relative brightness d (the skin, the surround, the hole's floor),
  so the step of the same area sits at x_e = -1 + (integral of b^2 da - d (x_p(A) + 1)) / (1 - d).

The radius itself is not known to better than the ring's specification allows, so the pipeline
corrects by the middle of that range and states the rest in the pose's covariance
(``correction_mm``), with the centre's sensitivity to f from the same model. The model predicts
the centre's shift with f within 5 % on the simulator's rings (0.38 against 0.40 mm per mm of
fillet at 30-45 degrees). What the model leaves out,
stated there too: a sensor gamma other than 1 and the glaze's specular lobe reshape the strip's
brightness; at 45 degrees either moves the step by under a tenth of f.
"""

from __future__ import annotations

import numpy as np

from ringlocd.geometry import RING
from ringlocd.pipeline.numeric import norms

# What the model leaves out (the module docstring), as a share of the mid-range correction.
MODEL_ERROR_SHARE = 0.25


def edge_shift(k: np.ndarray, d: float) -> np.ndarray:
    """How far (units of the fillet radius) the step seen moves into the ceramic, per edge point
    with line-of-sight slope ``k`` against a background of relative brightness ``d``."""
    k = np.asarray(k, dtype=float)
    d = float(np.clip(d, 0.0, 0.9))
    # The strip ends at the silhouette where the edge faces away from the camera (k < 0).
    end = np.where(k < 0, np.arctan2(1.0, np.maximum(-k, 1e-12)), np.pi / 2)
    s2 = np.sin(2 * end)
    area = end / 2 + s2 / 4 + k * np.sin(end) ** 2 + k * k * (end / 2 - s2 / 4)
    width = np.sin(end) + k * (1 - np.cos(end))  # x_p(A) + 1
    return np.asarray(1.0 - (area - d * width) / (1.0 - d))


def point_shifts(
    points: np.ndarray, toward: np.ndarray, tan_theta: float, d: float, rim: bool
) -> np.ndarray:
    """Per edge point (plane coordinates relative to the ring's centre, (N, 2)), the radial shift
    (mm per mm of fillet, positive outward from the centre) of the step seen.

    ``toward`` is the unit in-plane direction toward the camera and ``tan_theta`` the tilt's
    tangent. The rim's void lies outward, the hole's inward.
    """
    radial = points / np.maximum(norms(points, axis=1, keepdims=True), 1e-9)
    cos_phi = radial @ toward
    outward = 1.0 if rim else -1.0
    k = outward * tan_theta * cos_phi
    # The step moves into the ceramic: inward for the rim, outward for the hole.
    return np.asarray(-outward * edge_shift(k, d))


def correction_mm() -> tuple[float, float]:
    """The fillet radius the pipeline corrects for (the middle of the ring's range) and the
    sigma (mm) it states for the truth's distance from it.

    One ring's fillet does not change from frame to frame, so what is left after the correction
    is a bias that every pose of that ring shares, and each pose's r95 must hold it even for a
    ring at either end of the range. So the range's half-width is stated as one sigma (a uniform
    spread's sigma, half-width / sqrt(3), would leave rings at the ends outside their r95 up to
    one time in six), with the model's own error added.
    """
    lo, hi = RING.fillet_mm
    mid = 0.5 * (lo + hi)
    return mid, float(np.hypot(0.5 * (hi - lo), MODEL_ERROR_SHARE * mid))
