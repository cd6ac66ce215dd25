"""Hard cases (the paper: add the samples the detector did not recognise, and retrain).

A frame is hard when the pipeline rejected a proposal on it, or when the learned and the
classical detector disagree about where the rings are. ``ringlocd record --keep-hard`` keeps only
such frames; ``ringlocd train-detector --extra-take`` trains on them.
"""

from __future__ import annotations

import numpy as np

from ringlocd.frames import DepthFrame, GrayFrame, Intrinsics
from ringlocd.pipeline.detect import Detector, proposals
from ringlocd.pipeline.locate import PipelineConfig, locate_pair
from ringlocd.pipeline.types import Detection


def _unmatched(a: list[Detection], b: list[Detection]) -> int:
    """How many boxes of ``a`` have no box of ``b`` whose centre is within half their size."""
    n = 0
    for d in a:
        limit = 0.5 * min(d.box[2], d.box[3])
        if not any(np.hypot(*np.subtract(d.centre, e.centre)) <= limit for e in b):
            n += 1
    return n


def hard_reasons(
    gray: GrayFrame,
    depth: DepthFrame,
    intr: Intrinsics,
    learned: Detector,
    classical: Detector,
) -> list[str]:
    """Why this frame is a hard case (an empty list: it is not).

    The learned detector's proposals come from the pipeline's own run, so it runs once.
    """
    result = locate_pair(gray, depth, intr, PipelineConfig(detector=learned))
    reasons = [f"rejected: {r.reason}" for r in result.rejected]
    a, b = list(result.proposals), proposals(classical, gray.image)
    only_a, only_b = _unmatched(a, b), _unmatched(b, a)
    if only_a or only_b:
        reasons.append(
            f"detectors disagree: {only_a} box(es) only {learned.name}, "
            f"{only_b} only {classical.name}"
        )
    return reasons
