"""Accuracy beyond static_balance at 20 deg: oneshot, 400P dynamic_fast and a 40 deg tilt, each
against the simulator's truth with the physical budget (0.5 mm at the entry point; 3 deg for the
normal on 800P depth, 6 on 400P)."""

from __future__ import annotations

import numpy as np
import pytest

from ringlocd.bench.matching import match, normal_error_deg
from ringlocd.clock import VirtualClock
from ringlocd.drivers import camera_for_url
from ringlocd.modes import MODES
from ringlocd.pipeline import locate_pair

pytestmark = pytest.mark.slow


@pytest.mark.parametrize(
    ("mode", "tilt", "every_ring"),
    [
        ("oneshot", 15.0, True),
        # 400P smooths the hole floor up, so some rings fail the height gate (bench robustness:
        # recall 0.33 in this mode, issue 11). What it publishes must still be right.
        ("dynamic_fast", 15.0, False),
        ("static_balance", 40.0, True),
        ("oneshot", 40.0, True),
    ],
)
def test_rings_are_located_within_the_budget(mode: str, tilt: float, every_ring: bool) -> None:
    url = f"sim://?seed=21&rings=3&distractors=1&tilt_deg={tilt}&distance_mm=400&clock=virtual"
    errors = []
    with camera_for_url(url, clock=VirtualClock()) as cam:
        for _ in range(2):
            gray, depth = cam.acquire(mode)
            assert gray.mode == mode
            result = locate_pair(gray, depth, cam.intrinsics)
            assert depth.truth is not None
            m = match(result.markers, depth.truth.markers)
            if every_ring:
                assert None not in m.of_truth, [r.reason for r in result.rejected]
            assert m.false_positives == ()
            for j, i in enumerate(m.of_truth):
                if i is None:
                    continue
                pose, truth = result.markers[i], depth.truth.markers[j]
                err = float(np.linalg.norm(np.subtract(pose.entry_point_mm, truth.entry_point_mm)))
                assert pose.normal is not None
                # 400P doubles the depth noise, and so the plane's tilt noise: twice the budget.
                budget_deg = 3.0 * MODES[mode].depth_scale_px
                assert normal_error_deg(pose.normal, truth.normal) < budget_deg
                assert err <= max(pose.r95_mm or 0.0, 0.1) * 2  # within twice what it states
                errors.append(err)
    assert errors and max(errors) < 0.5, errors
