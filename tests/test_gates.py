"""Every gate trips: on a scene, with the limit it guards set where a sound ring fails it, or as a
unit. A gate that cannot trip protects nothing."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from ringlocd.bench.matching import match
from ringlocd.clock import VirtualClock
from ringlocd.drivers import camera_for_url
from ringlocd.frames import DepthFrame, GrayFrame, Intrinsics
from ringlocd.geometry import RING
from ringlocd.pipeline import PipelineConfig, locate_pair
from ringlocd.pipeline.detect import make_detector
from ringlocd.pipeline.gate import (
    GateLimits,
    check_height,
    check_radii,
    check_registration,
    height_decides,
)
from ringlocd.pipeline.height import Height, decide
from ringlocd.pipeline.mask import Blob, Ellipse
from ringlocd.pipeline.refine import refine_ring
from ringlocd.pipeline.types import Rejection

SCENE = "sim://?seed=7&rings=2&distractors=2&tilt_deg=20&clock=virtual"


@pytest.fixture(scope="module")
def pair() -> tuple[GrayFrame, DepthFrame, Intrinsics]:
    with camera_for_url(SCENE, clock=VirtualClock()) as cam:
        gray, depth = cam.acquire("static_balance")
        return gray, depth, cam.intrinsics


def _reasons(pair: tuple[GrayFrame, DepthFrame, Intrinsics], **limits: float) -> list[str]:
    gray, depth, intr = pair
    result = locate_pair(gray, depth, intr, PipelineConfig(limits=GateLimits(**limits)))
    return [r.reason for r in result.rejected] + ["pose"] * len(result.markers)


def test_the_scene_passes_with_the_shipped_limits(
    pair: tuple[GrayFrame, DepthFrame, Intrinsics],
) -> None:
    assert _reasons(pair).count("pose") == 2  # both rings; the sticker and electrode refused


@pytest.mark.parametrize(
    ("limits", "reason"),
    [
        ({"max_tilt_deg": 10.0}, "deg from the line of sight > 10"),
        ({"max_icp_shift_mm": 0.0}, "ICP moved the top plane"),
        ({"max_r95_mm": 0.01}, "uncertain: r95"),
        ({"max_plane_rms_mm": 0.01}, "top face not flat"),
        ({"duplicate_mm": 1000.0}, "duplicate of another detection"),
        ({"min_top_points": 100_000}, "too few depth points on the top face"),
        ({"min_edge_points": 100_000}, "too few usable gray edge points"),
        ({"height_tolerance_mm": 0.0}, "from skin to top face, expected 3.0"),
        ({"radius_allowance_mm": -1.0}, "radius"),
    ],
)
def test_each_gate_refuses_a_sound_ring_once_its_limit_is_out_of_reach(
    pair: tuple[GrayFrame, DepthFrame, Intrinsics], limits: dict[str, float], reason: str
) -> None:
    got = _reasons(pair, **limits)
    assert any(reason in r for r in got), got
    assert got.count("pose") < 2


def test_icp_gates_as_units() -> None:
    lim = GateLimits()
    assert check_registration(0.9, 0.5, 0.3, 0.1, lim) is None
    assert "ICP fitness 0.50 < 0.60" in (check_registration(0.5, 0.5, 0.3, 0.1, lim) or "")
    # rmse is judged against the frame's own top-face noise, with a 1.2 mm floor
    assert check_registration(0.9, 1.19, 0.1, 0.1, lim) is None
    assert "ICP rmse 1.30 mm > 1.25" in (check_registration(0.9, 1.3, 0.5, 0.1, lim) or "")
    assert "moved the top plane 0.60" in (check_registration(0.9, 0.5, 0.3, 0.6, lim) or "")


def test_a_height_with_a_sigma_must_stand_four_sigma_above_a_flat_look_alike() -> None:
    lim = GateLimits()
    # 0.5 mm + 4 x 0.35 = 1.9: 2.2 mm passes, as without a sigma; at 0.45 the bound is 2.3.
    assert check_height(2.2, lim, 0.35) is None and check_height(2.2, lim) is None
    reason = check_height(2.2, lim, 0.45) or ""
    assert "2.20 ± 0.45 mm" in reason and "needs 2.30" in reason
    # A sticker the pair reads high on a few pixels is refused by the bound, not the tolerance.
    assert "not 4 sigma above" in (check_height(2.1, lim, 0.5) or "")
    assert check_height(4.1, lim, 0.01) is not None  # the ring's own tolerance still holds
    # A sigma decides while a perfect ring could pass: 0.5 + 4 sd <= 3.
    assert height_decides(0.62, lim) and not height_decides(0.63, lim)
    # A height no comparison holds for is refused, with or without a sigma.
    assert check_height(float("nan"), lim) is not None
    assert check_height(float("nan"), lim, 0.1) is not None


def test_the_most_precise_deciding_height_decides_and_a_noisier_one_never_passes_easier() -> None:
    lim = GateLimits()
    model = Height(2.6, 0.1, "hole", 80)  # the depth model's hole: a sigma of its own
    matcher = Height(2.6, None, "hole", 80)  # a matcher's floor: no sigma
    # The pair's 0.3 mm is the less precise: the depth decides and passes.
    chosen, reason = decide(model, Height(3.1, 0.3, "pair", 40), lim)
    assert chosen.source == "hole" and reason is None
    # A pair height that can decide replaces a matcher's, and its bound (0.5 + 4 x 0.6) holds.
    chosen, reason = decide(matcher, Height(2.7, 0.6, "pair", 12), lim)
    assert chosen.source == "pair" and "needs 2.90" in (reason or "")
    # One that cannot (sd > 0.625) leaves the matcher's on the tolerance alone, as before.
    chosen, reason = decide(matcher, Height(0.2, 0.9, "pair", 6), lim)
    assert chosen is matcher and reason is None
    # A depth height at 0.7 mm cannot decide, but it keeps its own bound: 2.6 mm passed the
    # tolerance alone, where a 0.5 mm look-alike read at that sigma passes 1.6 % of the frames.
    noisy = Height(2.6, 0.7, "hole", 40)
    assert "not 4 sigma above" in (decide(noisy, None, lim)[1] or "")
    assert decide(Height(3.4, 0.7, "hole", 40), None, lim)[1] is None  # 4.1 sigma above


def test_radius_and_height_gates_as_units() -> None:
    lim = GateLimits()
    assert check_height(RING.height_mm, lim) is None
    assert "height 0.10 mm" in (check_height(0.1, lim) or "")  # a flat sticker
    mm_px = 0.5
    tol = lim.radius_allowance_mm + lim.radius_model_px * mm_px + 3 * 0.05
    assert (
        check_radii(RING.outer_radius_mm + tol - 1e-6, RING.hole_radius_mm, 0.05, mm_px, lim)
        is None
    )
    assert "outer radius" in (
        check_radii(RING.outer_radius_mm + tol + 0.01, 5.0, 0.05, mm_px, lim) or ""
    )
    assert "hole radius" in (
        check_radii(12.0, RING.hole_radius_mm - tol - 0.01, 0.05, mm_px, lim) or ""
    )


def test_look_alikes_and_a_blob_without_a_hole_are_refused_by_name(
    pair: tuple[GrayFrame, DepthFrame, Intrinsics],
) -> None:
    # The classical detector proposes the electrodes and stickers; their 3D shape refuses them.
    with camera_for_url("sim://?seed=12&rings=0&distractors=4&clock=virtual") as cam:
        gray, depth = cam.acquire("static_balance")
        config = PipelineConfig(detector=make_detector("classical"))
        result = locate_pair(gray, depth, cam.intrinsics, config)
    assert result.markers == () and len(result.rejected) == 4
    assert all("from skin to top face" in r.reason for r in result.rejected)
    # A blob whose analysis found no hole is refused before anything is fitted.
    g, _, intr = pair
    blob = Blob(
        (600, 350, 80, 80), Ellipse(640.0, 390.0, 30.0, 30.0, 0.0), None, np.zeros((0, 1, 2))
    )
    empty = np.zeros(0)
    got = refine_ring(g.image, blob, empty, empty, empty, intr, False, GateLimits(), lambda _: None)
    assert isinstance(got, Rejection) and got.reason == "no hole in the blob"


def test_the_height_falls_back_to_the_skin_when_the_hole_shows_no_depth(
    pair: tuple[GrayFrame, DepthFrame, Intrinsics],
) -> None:
    gray, depth, intr = pair
    assert depth.truth is not None
    blind = depth.depth.copy()
    vv, uu = np.mgrid[0 : intr.height, 0 : intr.width]
    for t in depth.truth.markers:
        u, v = intr.project(np.array([t.entry_point_mm]))[0]
        r_px = (RING.hole_radius_mm + 0.5) * intr.fx / t.entry_point_mm[2]
        blind[np.hypot(uu - u, vv - v) < r_px] = 0  # as at a steep tilt: no match in the hole
    result = locate_pair(gray, replace(depth, depth=blind), intr)
    m = match(result.markers, depth.truth.markers)
    assert None not in m.of_truth
    for pose in result.markers:
        assert pose.quality["height_from"] == "skin"
    for j, i in enumerate(m.of_truth):
        assert i is not None
        err = np.linalg.norm(
            np.subtract(result.markers[i].entry_point_mm, depth.truth.markers[j].entry_point_mm)
        )
        assert err < 0.5
