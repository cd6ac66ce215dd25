"""Match estimated poses to ground-truth rings, and the error measures the benches report."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ringlocd.frames import MarkerTruth
from ringlocd.pipeline.types import RingPose

MATCH_MM = 5.0  # an estimate within this distance of a true ring is that ring


@dataclass(frozen=True)
class Match:
    """For each true ring, the index of its estimate (or None); the estimates left over."""

    of_truth: tuple[int | None, ...]
    false_positives: tuple[int, ...]


def match(poses: tuple[RingPose, ...], truth: tuple[MarkerTruth, ...]) -> Match:
    """Greedy nearest matching within MATCH_MM, closest pairs first (deterministic)."""
    pairs = sorted(
        (float(np.linalg.norm(np.subtract(p.entry_point_mm, t.entry_point_mm))), i, j)
        for i, p in enumerate(poses)
        for j, t in enumerate(truth)
    )
    of_truth: list[int | None] = [None] * len(truth)
    used: set[int] = set()
    for dist, i, j in pairs:
        if dist > MATCH_MM:
            break
        if i in used or of_truth[j] is not None:
            continue
        of_truth[j] = i
        used.add(i)
    return Match(tuple(of_truth), tuple(i for i in range(len(poses)) if i not in used))


def normal_error_deg(
    estimate: tuple[float, float, float], truth: tuple[float, float, float]
) -> float:
    """Angle between two unit normals in degrees."""
    c = float(np.clip(np.dot(estimate, truth), -1.0, 1.0))
    return float(np.degrees(np.arccos(c)))


def repeatability(positions: np.ndarray) -> tuple[np.ndarray, float]:
    """Per-axis sample sigma and the paper's mean straight-line distance from the mean position."""
    mean = positions.mean(axis=0)
    sigma = positions.std(axis=0, ddof=1) if len(positions) > 1 else np.zeros(3)
    return sigma, float(np.linalg.norm(positions - mean, axis=1).mean())
