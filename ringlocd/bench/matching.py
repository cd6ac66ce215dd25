"""Match estimated poses to ground-truth rings, and the error measures the benches report."""

from __future__ import annotations

from dataclasses import dataclass
from math import lgamma

import numpy as np

from ringlocd.frames import Intrinsics, MarkerTruth
from ringlocd.geometry import RING
from ringlocd.modes import QualityMode
from ringlocd.pipeline.types import RingPose

MATCH_MM = 5.0  # an estimate within this distance of a true ring is that ring
# The benches' simulated frames carry the IR pair of their depth step, as the OAK driver's do
# (the sim's ``pair``), so that they measure the path a device's frames take (pipeline/pair.py).
AS_THE_DEVICE = "pair=1"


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


def match_in_reach(
    poses: tuple[RingPose, ...], truth: tuple[MarkerTruth, ...], mode: QualityMode, intr: Intrinsics
) -> tuple[Match, tuple[MarkerTruth, ...], int]:
    """match() for the true rings whose top face the mode's stereo search reaches
    (DisparityGrid.nearest_mm: 347 mm on the OAK-D Pro's 800P grid, 174 mm on 400P): the match
    over those rings, the rings, and how many lie nearer. No pipeline measures a ring the camera
    gives no depth of, so the benches count those apart instead of as misses; a pose on one
    (a tilted ring whose far side is in reach) is neither a match nor a false one."""
    nearest = mode.disparity_grid(intr.fx, intr.baseline_mm).nearest_mm
    reach = [t.entry_point_mm[2] + RING.height_mm * t.normal[2] >= nearest for t in truth]
    m = match(poses, truth)
    kept = tuple(t for t, r in zip(truth, reach, strict=True) if r)
    of_kept = tuple(i for i, r in zip(m.of_truth, reach, strict=True) if r)
    return Match(of_kept, m.false_positives), kept, len(truth) - len(kept)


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


def share_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """The exact (Clopper-Pearson) interval of a share seen as ``k`` of ``n``.

    A bench cell of a few dozen poses cannot tell a calibrated 95 % coverage from 100 % (18 of
    18, at ``--scenes 2 --frames 3``, comes up 40 % of the time at 95 %), so a cell's coverage is
    judged by whether this interval meets the target band, not by its point value. The price:
    with 18 poses, 13 of 18 (0.72) still meets 0.90 within the interval, so per cell only gross
    under-coverage shows; the pooled row, about +-0.01 wide, is the calibration check.
    """
    if not 0 <= k <= n or n == 0:
        raise ValueError(f"a share needs 0 <= k <= n and n > 0, got {k} of {n}")
    tail = (1.0 - confidence) / 2.0
    i = np.arange(n + 1)
    log_comb = lgamma(n + 1) - np.array([lgamma(j + 1) + lgamma(n - j + 1) for j in range(n + 1)])

    def at_most(m: int, p: float) -> float:  # P(X <= m) for X ~ Binomial(n, p): falls with p
        j = i[: m + 1]
        return float(np.exp(log_comb[: m + 1] + j * np.log(p) + (n - j) * np.log1p(-p)).sum())

    def solve(m: int, target: float) -> float:  # the p where P(X <= m) = target, by bisection
        a, b = 1e-12, 1.0 - 1e-12
        for _ in range(45):
            mid = (a + b) / 2
            a, b = (mid, b) if at_most(m, mid) > target else (a, mid)
        return (a + b) / 2

    lower = 0.0 if k == 0 else solve(k - 1, 1.0 - tail)  # P(X >= k) = tail
    upper = 1.0 if k == n else solve(k, tail)  # P(X <= k) = tail
    return lower, upper
