"""Stage 7, the height check's evidence: which measurement of the ring's height decides.

The height, 3 mm from the skin seen through the hole to the top face, is what tells a ring from
a flat look-alike with a ring's radii (a sticker). Up to two measurements of it exist:

- the depth's, from the hole's depth points (or, at steep tilts, the skin around the ring);
- the IR pair's, where the frame has one (pair.py), from the hole's skin on the images.

A measurement with a stated sigma is checked against the flat look-alike bound with it
(gate.check_height), and among those that can decide (gate.height_decides) the more precise
one does. The depth's height states a sigma only through the hole and only where no stereo
matcher made the depth (the source states no matcher bias: the simulator's depth model, another
sensor's take): a matcher pulls the hole's small floor toward the face by far more than its
stated bias (1-2.8 mm at 500-600 mm on the simulator's matcher), and the skin around the ring
need not lie where the ring's base does. Where nothing can decide, the depth's height does, with
its own sigma where it states one: a noisier height must not pass more easily than a precise
one (on the tolerance alone a flat 0.5 mm look-alike read at sigma 0.7 mm passes 1.6 % of the
frames). A height stating none, a matcher's, decides on the tolerance alone, as before the
pair existed: its errors lean toward a flat look-alike's reading, so they refuse rings rather
than publish look-alikes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ringlocd.frames import Intrinsics
from ringlocd.pipeline.fit import Plane, mad_scale
from ringlocd.pipeline.gate import GateLimits, check_height, height_decides
from ringlocd.pipeline.uncertainty import depth_inflation


@dataclass(frozen=True)
class Height:
    """One measurement of the top face's height above the skin (mm): its sigma where it states
    one, where it comes from ("hole", "skin" or "pair") and on how many points or pixels."""

    mm: float
    sd_mm: float | None
    source: str
    points: int


def hole_sd(
    plane: Plane, floor: np.ndarray, intr: Intrinsics, face_var_mm2: float, rounding_mm: float
) -> float:
    """The sigma of a height measured on the depth's ``floor`` points through the hole below
    ``plane``: the floor's robust scatter over its points, inflated for neighbours that share an
    error; the face's offset variance (``face_var_mm2``, its rounding in it); and the floor's own
    rounding, taken as the face's (``rounding_mm``: the same depth, 3 mm farther). Below 20
    points no inflation is measured (uncertainty.depth_inflation), so there the sigma can be
    low; it then only makes the depth preferred to the pair, and the check it decides binds no
    less than the tolerance alone did."""
    h = plane.signed_distance(floor)
    uv = intr.project(floor)
    inflation = depth_inflation(uv[:, 0], uv[:, 1], h)
    spread = mad_scale(h) ** 2 * inflation / len(h)
    return float(np.sqrt(spread + face_var_mm2 + rounding_mm**2))


def decide(depth: Height, pair: Height | None, limits: GateLimits) -> tuple[Height, str | None]:
    """The measurement that decides the height check, and the check's reason to refuse (None
    to pass): the most precise of those whose sigma can decide, else the depth's."""
    stated = [
        m
        for m in (depth, pair)
        if m is not None and m.sd_mm is not None and height_decides(m.sd_mm, limits)
    ]
    best = min(stated, key=lambda m: float(m.sd_mm or 0.0)) if stated else depth
    return best, check_height(best.mm, limits, best.sd_mm)
