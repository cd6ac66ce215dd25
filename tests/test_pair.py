"""The ring's top plane measured on the IR pair (pipeline/pair.py), where the matcher's depth is
biased on the narrow face: the affine-disparity fit itself, and the pipeline with and without it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from ringlocd.clock import VirtualClock
from ringlocd.drivers import camera_for_url
from ringlocd.errors import BadFrame
from ringlocd.frames import Intrinsics
from ringlocd.pipeline import PipelineConfig, locate_pair
from ringlocd.pipeline.cloud import axis_distance
from ringlocd.pipeline.fit import Plane
from ringlocd.pipeline.gate import GateLimits
from ringlocd.pipeline.height import Height
from ringlocd.pipeline.pair import (
    PairCrops,
    PairFit,
    PairPlane,
    _affine_of,
    _around,
    crops,
    fit_disparity,
    plane_of,
)
from ringlocd.pipeline.refine import _better_top

INTR = Intrinsics(1280, 800, 880.0, 880.0, 639.5, 399.5, baseline_mm=75.0)


def _dots(xs: np.ndarray, ys: np.ndarray, shape: tuple[int, int], sigma: float) -> np.ndarray:
    """Gaussian dots at sub-pixel positions, each sampled exactly (no interpolation)."""
    img = np.zeros(shape)
    for x, y in zip(xs, ys, strict=True):
        x0, y0 = int(x), int(y)
        if not (4 <= x0 < shape[1] - 5 and 4 <= y0 < shape[0] - 5):
            continue
        yy, xx = np.mgrid[y0 - 4 : y0 + 5, x0 - 4 : x0 + 5]
        img[y0 - 4 : y0 + 5, x0 - 4 : x0 + 5] += np.exp(
            -((xx - x) ** 2 + (yy - y) ** 2) / (2 * sigma**2)
        )
    return img


def test_plane_and_affine_disparity_are_one_and_the_same() -> None:
    plane = Plane(np.array([0.3, -0.2, -0.93]) / np.linalg.norm([0.3, -0.2, -0.93]), 410.0, 0, 0)
    origin = (700.0, 380.0)
    back = plane_of(_affine_of(plane, origin, INTR), origin, INTR)
    assert np.allclose(back.normal, plane.normal) and back.d == pytest.approx(plane.d)
    # d = f B / z at a pixel on the plane.
    abc = _affine_of(plane, origin, INTR)
    ray = np.array([(origin[0] - INTR.cx) / INTR.fx, (origin[1] - INTR.cy) / INTR.fy, 1.0])
    z = -plane.d / float(ray @ plane.normal)
    assert abc[2] == pytest.approx(INTR.fx * INTR.baseline_mm / z)


_FACE_SHAPE = (120, 420)


def _slanted_face() -> tuple[
    np.ndarray, np.ndarray, np.ndarray, tuple[float, float], np.ndarray, np.ndarray
]:
    """A slanted face's dots (x, y), its affine disparity about ``origin``, and the two views:
    rendered exactly (the right camera sees a dot at x - d(x, y)), with sensor-like noise."""
    rng = np.random.default_rng(3)
    shape, n = _FACE_SHAPE, _FACE_SHAPE[0] * _FACE_SHAPE[1] // 16
    xs, ys = rng.uniform(0, shape[1], n), rng.uniform(0, shape[0], n)
    truth = np.array([0.04, -0.03, 150.37])
    origin = (330.0, 60.0)
    d = truth[0] * (xs - origin[0]) + truth[1] * (ys - origin[1]) + truth[2]
    left = 60 * _dots(xs, ys, shape, 0.9) + 10 + rng.normal(0, 1.0, shape)
    right = 55 * _dots(xs - d, ys, shape, 0.9) + 12 + rng.normal(0, 1.0, shape)
    return xs, ys, truth, origin, left, right


def test_an_affine_disparity_is_found_on_a_dotted_pair_to_a_hundredth_of_a_pixel() -> None:
    # The fit starts 0.4 px off, as far as a block matcher's bias leaves it, and must land
    # within a hundredth of a pixel, honestly stated.
    _, _, truth, origin, left, right = _slanted_face()
    pair = PairCrops(
        left[:, 250:420].astype(np.float32), (250, 0), right.astype(np.float32), (0, 0)
    )
    vv, uu = np.mgrid[20:100, 270:400]
    fit = fit_disparity(pair, uu.ravel(), vv.ravel(), truth + np.array([0.0, 0.0, 0.4]), origin)
    assert fit is not None
    err = fit.abc[2] - truth[2]
    sd = float(np.sqrt(fit.cov[2, 2]))
    assert abs(err) < 0.01 and abs(err) < 4 * sd and sd < 0.01
    assert abs(fit.rows_px) < 0.01
    # Started beyond the fit's reach it gives up rather than answer.
    assert (
        fit_disparity(pair, uu.ravel(), vv.ravel(), truth + np.array([0.0, 0.0, 2.5]), origin)
        is None
    )


def test_pixels_an_occluder_covers_leave_the_fit_instead_of_inflating_its_sigma() -> None:
    """A needle nearer than the face covers a sixth of the window, with its own dots, and each
    camera sees it at its own disparity: its pixels are no part of the face's affine disparity,
    in either view. The fit keeps the clean pair's precision (the test above) and says how
    many pixels it kept; least squares stated 0.040 px there, for an error of 0.019 px."""
    xs, ys, truth, origin, left, right = _slanted_face()
    needle = 60 * _dots(xs + 7.3, ys + 3.1, _FACE_SHAPE, 0.9) + 10  # 8 px nearer than the face
    cols = np.arange(_FACE_SHAPE[1])[None, :]
    left = np.where((cols >= 310) & (cols < 330), needle, left)
    right = np.where((cols >= 152) & (cols < 172), np.roll(needle, -158, axis=1), right)
    pair = PairCrops(
        left[:, 250:420].astype(np.float32), (250, 0), right.astype(np.float32), (0, 0)
    )
    vv, uu = np.mgrid[20:100, 270:400]
    fit = fit_disparity(pair, uu.ravel(), vv.ravel(), truth + np.array([0.0, 0.0, 0.4]), origin)
    assert fit is not None
    err, sd = fit.abc[2] - truth[2], float(np.sqrt(fit.cov[2, 2]))
    assert abs(err) < 0.01 and abs(err) < 4 * sd and sd < 0.01
    # Of the needle's 20 of 130 columns in the left view, and as many the right view's needle
    # spoils, the dotted pixels are left out (those between the dots match anything as dark).
    assert 0.6 * uu.size < fit.pixels < 0.95 * uu.size


@pytest.mark.parametrize("rows", [0.3, -0.6])
def test_the_fit_holds_where_the_right_views_rows_are_off(rows: float) -> None:
    """A real rectification leaves the right view's rows a little off the left's (a knock, heat
    moves it more): the fit measures that offset with the disparity, and gives up beyond a
    pixel, where it is not the calibration's any more."""
    rng = np.random.default_rng(4)
    shape, n = (120, 420), 120 * 420 // 16
    xs, ys = rng.uniform(0, shape[1], n), rng.uniform(0, shape[0], n)
    truth, origin = np.array([0.02, 0.01, 150.62]), (330.0, 60.0)
    d = truth[0] * (xs - origin[0]) + truth[1] * (ys - origin[1]) + truth[2]
    left = 60 * _dots(xs, ys, shape, 0.9) + 10 + rng.normal(0, 1.0, shape)

    def fitted(e: float) -> object:
        right = 55 * _dots(xs - d, ys + e, shape, 0.9) + 12 + rng.normal(0, 1.0, shape)
        pair = PairCrops(
            left[:, 250:420].astype(np.float32), (250, 0), right.astype(np.float32), (0, 0)
        )
        vv, uu = np.mgrid[20:100, 270:400]
        return fit_disparity(
            pair, uu.ravel(), vv.ravel(), truth + np.array([0.0, 0.0, 0.3]), origin
        )

    fit = fitted(rows)
    assert isinstance(fit, PairFit)
    # The disparity is what the pose uses; the rows' offset is a diagnostic, read to a few
    # hundredths (0.284 for 0.3 here).
    assert abs(fit.abc[2] - truth[2]) < 0.01 and abs(fit.rows_px - rows) < 0.03
    assert fitted(1.5) is None


def _matched(url: str) -> tuple:
    with camera_for_url(url + "&stereo=matched", clock=VirtualClock()) as cam:
        gray, depth = cam.acquire("static_balance")
        return gray, depth, cam.intrinsics


def test_the_pair_measures_the_face_and_the_height_the_matchers_depth_gets_wrong() -> None:
    # At 380 mm and 30 deg the matcher puts these rings' faces 0.2-0.35 mm toward the camera
    # and their hole's skin 1-1.3 mm too high (test_sim, test_robustness). Gates lifted but for
    # the geometry, so both runs give every ring.
    gray, depth, intr = _matched("sim://?seed=7&rings=3&distractors=0&distance_mm=380&tilt_deg=30")
    assert depth.pair is not None and depth.truth is not None
    lifted = PipelineConfig(
        limits=GateLimits(max_r95_mm=99.0, height_tolerance_mm=99.0, flat_sigmas=0.0)
    )
    with_pair = locate_pair(gray, depth, intr, lifted)
    without = locate_pair(gray, replace(depth, pair=None), intr, lifted)
    assert len(with_pair.markers) == len(without.markers) == 3

    def along(p):
        t = min(
            depth.truth.markers,
            key=lambda t: np.linalg.norm(np.subtract(t.entry_point_mm, p.entry_point_mm)),
        )
        e = np.subtract(p.entry_point_mm, t.entry_point_mm)
        return float(np.linalg.norm(e)), float(
            e @ np.array(p.entry_point_mm) / np.linalg.norm(p.entry_point_mm)
        )

    for p in with_pair.markers:
        err, _ = along(p)
        assert err <= p.r95_mm and p.quality["matching_bias_mm"] == 0.0
    errs_with = [abs(along(p)[1]) for p in with_pair.markers]
    errs_without = [abs(along(p)[1]) for p in without.markers]
    assert max(errs_with) < 0.1 < min(errs_without)
    heights = [
        p.quality["height_mm"] for p in with_pair.markers if p.quality["height_from"] == "pair"
    ]
    assert len(heights) >= 2 and all(abs(h - 3.0) < 0.4 for h in heights)
    assert all(p.quality["height_mm"] < 2.4 for p in without.markers)  # the matcher's floor


def test_a_flat_look_alike_stands_no_height_in_the_pair() -> None:
    # The first distractor is a sticker with a hole: a ring's radii and no height. With the
    # first height check left to the pair, it must still be refused, on its height.
    gray, depth, intr = _matched("sim://?seed=7&rings=2&distractors=1&distance_mm=380&tilt_deg=20")
    res = locate_pair(gray, depth, intr)
    assert len(res.markers) == 2 and all(p.quality["height_from"] == "pair" for p in res.markers)
    flat = [r.reason for r in res.rejected if r.reason.startswith("height")]
    assert flat and all(abs(float(r.split()[1])) < 0.5 for r in flat)


def test_a_far_ring_stands_on_a_pair_height_whose_sigma_clears_a_flat_look_alike() -> None:
    # At 540 mm the hole shows the pair some 40 pixels: the height's sigma is over the 1/3 mm
    # the gate once asked for (which refused every ring here), but 4 of it above a 0.5 mm
    # look-alike still leaves a ring's 3 mm room. Where the pair cannot decide, the matcher's
    # floor (about 1 mm here) refuses the ring, on its height.
    gray, depth, intr = _matched("sim://?seed=7&rings=3&distractors=1&distance_mm=540&tilt_deg=15")
    assert depth.truth is not None
    res = locate_pair(gray, depth, intr)
    on_pair = [p for p in res.markers if p.quality["height_from"] == "pair"]
    assert any(p.quality["height_sd_mm"] > 1.0 / 3.0 for p in on_pair)
    for p in res.markers:
        err = min(
            np.linalg.norm(np.subtract(t.entry_point_mm, p.entry_point_mm))
            for t in depth.truth.markers
        )
        assert err <= p.r95_mm
    # Every ring is accounted for: published, or refused on its height.
    assert len(res.markers) + len(res.rejected) >= len(depth.truth.markers)
    assert res.rejected and all(r.reason.startswith("height") for r in res.rejected)


def test_a_pair_that_breaks_the_frame_contract_is_a_bad_frame() -> None:
    gray, depth, intr = _matched("sim://?seed=7&rings=1&distractors=0&distance_mm=400")
    assert depth.pair is not None
    with pytest.raises(BadFrame, match="IR pair right"):
        locate_pair(gray, replace(depth, pair=(depth.pair[0], depth.pair[1][:, :-1])), intr)
    with pytest.raises(BadFrame, match="IR pair"):
        locate_pair(gray, replace(depth, pair=depth.pair[0]), intr)  # type: ignore[arg-type]


def test_crops_hold_the_ring_and_where_its_disparities_put_it_in_the_right_image() -> None:
    left = np.zeros(INTR.shape, np.float32)
    right = np.zeros(INTR.shape, np.float32)
    z = np.full(100, 400.0)
    c = crops((left, right), (600, 380, 40, 40), z, INTR)
    assert c is not None
    d = INTR.fx * INTR.baseline_mm / 400.0  # 165 px
    x0, _ = c.right_at
    assert x0 <= 600 - 24 - d and x0 + c.right.shape[1] >= 640 + 24 - d
    assert crops((left, right), (600, 380, 40, 40), z, replace(INTR, baseline_mm=0.0)) is None


def _tilted(deg: float, d: float) -> Plane:
    """A plane toward the camera (normal -z), tilted by ``deg`` about x, ``d`` mm off."""
    t = np.radians(deg)
    return Plane(np.array([0.0, np.sin(t), -np.cos(t)]), d, 0.3, 500)


def test_each_part_of_the_top_plane_comes_from_the_measurement_that_states_it_better() -> None:
    centre = np.array([10.0, -5.0, 450.0])
    ray = centre / np.linalg.norm(centre)
    depth = _tilted(20.0, 420.0)
    pair_plane = _tilted(22.0, 421.0)
    tight, loose = np.eye(2) * 1e-5, np.eye(2) * 1e-3

    def pair(offset_var: float, tilt: np.ndarray) -> PairPlane:
        return PairPlane(pair_plane, offset_var, tilt, Height(3.0, 0.1, "pair", 40))

    assert _better_top(depth, 0.01, tight, None, centre).plane is depth
    same = _better_top(depth, 0.01, tight, pair(0.04, loose), centre)
    assert same.plane is depth and (same.offset_from, same.tilt_from) == ("depth", "depth")
    whole = _better_top(depth, 0.04, loose, pair(0.01, tight), centre)
    assert whole.plane is pair_plane and (whole.offset_from, whole.tilt_from) == ("pair", "pair")
    assert whole.offset_var == 0.01 and whole.tilt_cov is tight
    # The pair's offset with the depth's tilt: the depth's normal, through the point where the
    # pair's plane meets the centre's ray; and the other way round.
    for offset_from, tilt_from, args in (
        ("pair", "depth", (0.04, tight, pair(0.01, loose))),
        ("depth", "pair", (0.01, loose, pair(0.04, tight))),
    ):
        top = _better_top(depth, *args[:2], args[2], centre)
        assert (top.offset_from, top.tilt_from) == (offset_from, tilt_from)
        normal = (pair_plane if tilt_from == "pair" else depth).normal
        at = (pair_plane if offset_from == "pair" else depth).intersect(ray[None, :])[0]
        assert np.allclose(top.plane.normal, normal)
        assert abs(float(top.plane.signed_distance(at[None, :])[0])) < 1e-9
        assert top.offset_var == 0.01 and top.tilt_cov is tight


def test_a_pair_the_depth_measures_better_leaves_the_pose_as_the_depth_alone_gives_it() -> None:
    # Far and tilted, the face's own dots measure its plane 3-8 times less certainly than the
    # depth model's six averaged frames. Taken whole, the pair refused these rings as uncertain;
    # now the depth's plane stands, and the poses are the depth's to the bit.
    url = "sim://?seed=4&rings=3&distractors=0&distance_mm=560&tilt_deg=35&clock=virtual&pair=1"
    with camera_for_url(url, clock=VirtualClock()) as cam:
        gray, depth = cam.acquire("static_balance")
        intr = cam.intrinsics
    assert depth.pair is not None
    with_pair = locate_pair(gray, depth, intr)
    without = locate_pair(gray, replace(depth, pair=None), intr)
    assert len(with_pair.markers) == len(without.markers) == 3
    for a, b in zip(with_pair.markers, without.markers, strict=True):
        assert (a.quality["offset_from"], a.quality["tilt_from"]) == ("depth", "depth")
        assert a.entry_point_mm == b.entry_point_mm and a.cov_mm2 == b.cov_mm2


def test_the_window_part_that_can_see_a_face_holds_every_pixel_that_does() -> None:
    # _around cuts the pair's window down to where a disc of the plane can project, so that the
    # face's and the hole's pixels are found on a few thousand pixels instead of every one; it
    # must never cut one that sees the disc (the fits would then change).
    rng = np.random.default_rng(5)
    box = (300, 150, 600, 500)
    x, y, w, h = box
    vv, uu = np.mgrid[y : y + h, x : x + w]
    rays = np.column_stack(
        [(uu.ravel() - INTR.cx) / INTR.fx, (vv.ravel() - INTR.cy) / INTR.fy, np.ones(uu.size)]
    )
    for _ in range(20):
        n = np.array([*rng.uniform(-0.6, 0.6, 2), -1.0])
        n /= np.linalg.norm(n)
        at = np.array(
            [rng.uniform(-60.0, 60.0), rng.uniform(-40.0, 40.0), rng.uniform(300.0, 600.0)]
        )
        plane = Plane(n, -float(n @ at) + rng.uniform(-2.0, 2.0), 0.0, 0)
        r = rng.uniform(4.0, 14.0)
        seen = axis_distance(plane.intersect(rays), n, at) < r
        sx, sy, sw, sh = _around(box, plane, at, r, INTR)
        inside = (
            (uu.ravel() >= sx)
            & (uu.ravel() < sx + sw)
            & (vv.ravel() >= sy)
            & (vv.ravel() < sy + sh)
        )
        assert seen.any() and not np.any(seen & ~inside)
        assert sw * sh < 0.25 * w * h  # and it is a small part
