"""Exposure control on the rings: the next acquisition's exposure from this one's ring levels.

A fixed exposure suits one distance. The flood's light on the ceramic falls with the square of the
distance (x1.8 at 300 mm against 400 mm, x0.44 at 600 mm), the flood's hot spot and the lens's
vignetting add up to x2 across the field, and a real unit's flood power, the room's ambient light
and the glaze differ from any model of them. A clipped ring has no edges (mask.py refuses it and
says so) and a dim one has noisy ones, so the daemon steers the exposure between acquisitions,
from what the rings themselves show. Skin and the black surround fill most of the image: a mean
over it would leave the ceramic clipped.

The rule, per frame:

- **Level**: the median, over the detector's boxes, of each box's LEVEL_PERCENTILE-th
  percentile. The annulus covers 65 % of its box at any tilt (an ellipse fills pi/4 of its box,
  the hole takes (5/12)^2 of it), so that percentile lies in the ceramic, below the glaze's small
  highlight. The boxes are those of the published rings where there are any, so stickers and
  lit skin cannot steer it; else every proposal (clipped rings publish nothing), where the
  median ignores a lone white sticker.
- **Clipped** (the level at CLIPPED_DN): the next exposure is half this one. The level no longer
  says how far over it is, so the step is fixed; a few frames bring it down from x4.
- **Outside LOW_DN..HIGH_DN**: scale by TARGET_DN / level. TARGET_DN is 70 % of full scale, so a
  ring 40 % brighter than the median one (the hot spot, or a ring 18 % nearer) still does not
  clip; HIGH_DN keeps a tenth of the range free, LOW_DN is half the target, where the edges'
  signal-to-noise ratio has halved. Inside the band the exposure holds, so ring-to-ring spread
  does not make it hunt.
- **No proposal**: hold. Nothing to measure is no evidence of a wrong exposure.

A step starts from the frame's own ``GrayFrame.exposure``: a camera that could not give what
was asked (a take, or the OAK's gain limit) reports what it gave, so the controller never winds
up. A hold keeps what was asked: a sensor that applies gain in steps reports 0.996 for 1.0, and
holding the reported value would creep down by that much every frame. The decision is a pure
function of the frame, its result and what was asked. Which acquisition it reaches depends on
timing: the daemon captures the next pair while it processes this one.
"""

from __future__ import annotations

import math

import numpy as np

from ringlocd.frames import GrayFrame
from ringlocd.pipeline.mask import CLIPPED_DN
from ringlocd.pipeline.types import Box, FrameResult

LEVEL_PERCENTILE = 80.0
TARGET_DN = 180.0
HIGH_DN = 230.0
LOW_DN = 90.0
CLIPPED_STEP = 0.5


def _ring_boxes(result: FrameResult) -> list[Box]:
    """The proposals' boxes of the published rings (a box whose centre lies in a pose's ROI), or
    every proposal's box where none is published."""
    boxes = [det.box for det in result.proposals]
    published = [
        b
        for b in boxes
        if any(
            r[0] <= b[0] + b[2] / 2 < r[0] + r[2] and r[1] <= b[1] + b[3] / 2 < r[1] + r[3]
            for r in (m.roi for m in result.markers)
        )
    ]
    return published or boxes


def ring_level(image: np.ndarray, result: FrameResult) -> float | None:
    """The rings' level (DN) in ``image``: the median of their boxes' percentiles; None without
    a proposal."""
    levels = []
    for x, y, w, h in _ring_boxes(result):
        box = image[max(y, 0) : y + h, max(x, 0) : x + w]
        if box.size:
            levels.append(float(np.percentile(box, LEVEL_PERCENTILE)))
    return float(np.median(levels)) if levels else None


def next_exposure(gray: GrayFrame, result: FrameResult, asked: float | None = None) -> float:
    """The exposure (a multiple of the mode's) to ask for next, after ``gray`` gave ``result``;
    ``asked`` is what was asked for it (None: what it had), which a hold keeps. A frame whose
    exposure is not a positive number (a source's bad metadata) restarts at 1."""
    valid = math.isfinite(gray.exposure) and gray.exposure > 0
    present = gray.exposure if valid else 1.0
    level = ring_level(gray.image, result)
    if level is not None and level >= CLIPPED_DN:
        return present * CLIPPED_STEP
    if level is not None and (level > HIGH_DN or level < LOW_DN):
        return present * TARGET_DN / max(level, 1.0)
    return asked if asked is not None and valid else present
