"""Issue 11: the variation layer, blur-proof radii, each pose's uncertainty, one entry point."""

from __future__ import annotations

import json
import queue
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from ringlocd.bench import robustness
from ringlocd.clock import VirtualClock
from ringlocd.drivers import camera_for_url
from ringlocd.drivers.sim.stereo import MATCHED_BIAS_PX
from ringlocd.drivers.sim.variation import (
    AXES,
    ImagingParams,
    draw,
    draw_later,
    draw_layout,
    psf_kernel,
)
from ringlocd.errors import BadFrame, ConfigError
from ringlocd.frames import DepthFrame, GrayFrame
from ringlocd.modes import MODES
from ringlocd.pipeline import PipelineConfig, edges, fillet, locate_pair
from ringlocd.pipeline.fit import correlation_inflation
from ringlocd.pipeline.gate import GateLimits
from ringlocd.pipeline.mask import Ellipse
from ringlocd.pipeline.uncertainty import (
    depth_inflation,
    disparity_rounding,
    noise_before_rounding,
    on_disparity_grid,
    r95,
    rounding_covariance,
)
from ringlocd.recording import TakeWriter

from .daemon_util import DaemonProcess, client

SCENE = "sim://?seed=5&rings=2&distractors=0&tilt_deg=15&distance_mm=420&clock=virtual"


def _pair(url: str, mode: str = "static_balance") -> tuple[GrayFrame, DepthFrame, object]:
    with camera_for_url(url, clock=VirtualClock()) as cam:
        gray, depth = cam.acquire(mode)
        return gray, depth, cam.intrinsics


# --- the variation layer ------------------------------------------------------------------------
def test_every_axis_is_a_url_parameter_and_draw_stays_in_range() -> None:
    names = {f for f in ImagingParams.__dataclass_fields__}
    assert set(AXES) <= names
    rng = np.random.default_rng(0)
    for _ in range(20):
        values = {**draw(rng), **draw_later(rng), **draw_layout(rng)}
        assert set(values) <= names
        url = "sim://?" + "&".join(f"{k}={v}" for k, v in values.items())
        camera_for_url(url)  # parses and range-checks every drawn value
    with pytest.raises(ConfigError, match="psf_px"):
        camera_for_url("sim://?psf_px=9")


def test_psf_kernels_have_the_sigma_they_claim() -> None:
    for shape in ("gauss", "disc"):
        k = psf_kernel(2.0, shape).astype(np.float64)
        n = k.shape[0] // 2
        x = np.arange(-n, n + 1)
        assert abs(k.sum() - 1.0) < 1e-6
        sd = float(np.sqrt((k.sum(axis=0) * x**2).sum()))
        assert sd == pytest.approx(2.0, rel=0.1), shape


def test_blur_misalignment_and_motion_act_where_they_should() -> None:
    g0, d0, intr = _pair(SCENE)
    g1, d1, _ = _pair(SCENE + "&psf_px=2.5")
    # Blur acts on the gray image, not on the depth; the pipeline measures it on the rim.
    assert np.array_equal(d0.depth, d1.depth) and not np.array_equal(g0.image, g1.image)
    sharp, blurred = (locate_pair(g, d0, intr) for g in (g0, g1))  # type: ignore[arg-type]
    assert len(sharp.markers) == len(blurred.markers) == 2
    for a, b in zip(sharp.markers, blurred.markers, strict=True):
        assert b.quality["blur_px"] > a.quality["blur_px"] + 1.0
    # Motion between the steps: the depth step's truth moved by motion_mm, the gray one's not.
    g2, d2, _ = _pair(SCENE + "&motion_mm=2")
    assert d2.truth is not None and g2.truth is not None
    moved = np.subtract(d2.truth.markers[0].entry_point_mm, g2.truth.markers[0].entry_point_mm)
    assert float(np.linalg.norm(moved)) == pytest.approx(2.0, abs=1e-6)
    # Misregistration: the source states it, as a calibrated device would.
    _, _, intr = _pair(SCENE + "&misalign_px=1")
    assert intr.registration_px == pytest.approx(1 / np.sqrt(2))  # type: ignore[attr-defined]


def test_the_projectors_dots_are_axes_that_show_in_oneshot_alone() -> None:
    """The dots' size and density change oneshot's gray image and nothing else, and the bench
    sweeps them in oneshot, where they show."""
    dots = "&dot_sigma_px=1.8&dot_density=0.015"
    g0, d0, _ = _pair(SCENE, "oneshot")
    g1, d1, _ = _pair(SCENE + dots, "oneshot")
    assert np.array_equal(d0.depth, d1.depth) and not np.array_equal(g0.image, g1.image)
    s0, _, _ = _pair(SCENE)
    s1, _, _ = _pair(SCENE + dots)
    assert np.array_equal(s0.image, s1.image)
    url, mode, _ = robustness.scene_url(robustness.Cell("dot_density", 0.015), 0)
    assert mode == "oneshot" and "dot_density=0.015" in url
    assert robustness.scene_url(robustness.Cell("psf_px", 0.5), 0)[1] == "static_balance"


def test_the_skins_reflectance_is_an_axis_that_leaves_the_ceramic_and_the_depth_alone() -> None:
    """Fair skin reflects about twice what the darkest does at 850 nm: the skin's pixels scale
    with skin_albedo, the ceramic's and the depth do not."""
    bare = SCENE + "&surround=0"
    dark, d0, _ = _pair(bare + "&skin_albedo=0.3")
    fair, d1, _ = _pair(bare + "&skin_albedo=0.7")
    assert np.array_equal(d0.depth, d1.depth)
    # Most of the view is skin; the top 0.1 % is the ceramic (albedo 0.9 in both).
    skin = [float(np.percentile(g.image, 90)) for g in (dark, fair)]
    ceramic = [float(np.percentile(g.image, 99.9)) for g in (dark, fair)]
    assert skin[1] / skin[0] == pytest.approx(0.7 / 0.3, rel=0.1)
    assert ceramic[1] == pytest.approx(ceramic[0], rel=0.03)


def test_a_ring_with_a_needle_in_its_hole_is_still_located_within_its_r95() -> None:
    """During the puncture the needle's tip sits on the entry point: the ring it stands in is
    located as without it, the needle changes only that ring's neighbourhood, and the truth
    stays the ring's."""
    base = "sim://?seed=4&rings=3&distractors=0&tilt_deg=20&distance_mm=450&clock=virtual"
    g0, d0, intr = _pair(base)
    g1, d1, _ = _pair(base + "&needle_mm=2.0&needle_deg=25")
    assert d0.truth == d1.truth and d1.truth is not None
    changed = np.argwhere(g0.image != g1.image)
    first = intr.project(np.array([d1.truth.markers[0].entry_point_mm]))[0]  # type: ignore[attr-defined]
    assert len(changed) > 0 and np.all(np.hypot(*(changed[:, ::-1] - first).T) < 200)
    res = locate_pair(g1, d1, intr)  # type: ignore[arg-type]
    assert len(res.markers) == 3, [r.reason for r in res.rejected]
    for m in res.markers:
        near = min(
            np.linalg.norm(np.subtract(m.entry_point_mm, t.entry_point_mm))
            for t in d1.truth.markers
        )
        assert near <= m.quality["r95_mm"]


def test_rings_stuck_a_millimetre_apart_are_each_located_and_the_sticker_below_refused() -> None:
    """Markers a clinician sticks close round one entry: three rings without surrounds 1 mm apart
    in a row and a sticker 1 mm below the middle one, at 530 mm. The detector trained on the
    body's slots alone proposed no box for the middle ring (its heatmap peak 0.07 against the
    threshold 0.1; 2 of 3 found on each of eight seeds); every ring is located within its r95
    now, and the sticker is refused on its height."""
    url = (
        "sim://?seed=1&rings=3&distractors=1&distance_mm=530&tilt_deg=8&surround=0&gap_mm=1"
        "&clock=virtual"
    )
    gray, depth, intr = _pair(url)
    assert depth.truth is not None
    res = locate_pair(gray, depth, intr)  # type: ignore[arg-type]
    assert len(res.markers) == 3, [r.reason for r in res.rejected]
    matched = set()
    for m in res.markers:
        errs = [
            float(np.linalg.norm(np.subtract(m.entry_point_mm, t.entry_point_mm)))
            for t in depth.truth.markers
        ]
        j = int(np.argmin(errs))
        matched.add(j)
        assert errs[j] <= m.quality["r95_mm"]
    assert matched == {0, 1, 2}
    (sticker,) = depth.truth.distractors
    near = intr.project(np.array([sticker.centre_mm]))[0]  # type: ignore[attr-defined]
    refused = [
        r
        for r in res.rejected
        if np.hypot(*(np.add(r.roi[:2], np.divide(r.roi[2:], 2)) - near)) < 30
    ]
    # The sticker is refused on its height (a box that spans it and its neighbour, refused for
    # want of depth on the blob it finds, may come with it).
    assert any(r.reason.startswith("height") for r in refused)


# --- blur-proof radii ---------------------------------------------------------------------------
def _blurred_disc(radius: float, sigma: float, bright_inside: bool) -> np.ndarray:
    h, c = 160, 80.3
    yy, xx = np.mgrid[0:h, 0:h]
    cover = np.zeros((h, h))
    for dy in np.linspace(-0.375, 0.375, 4):
        for dx in np.linspace(-0.375, 0.375, 4):
            cover += (xx + dx - c) ** 2 + (yy + dy - c) ** 2 < radius**2
    cover /= 16
    img = 200 * cover + 40 if bright_inside else 200 * (1 - cover) + 40
    blurred = cv2.GaussianBlur(img.astype(np.float32), (0, 0), sigma)
    return np.asarray(cv2.GaussianBlur(blurred, (0, 0), edges.PRE_BLUR_PX))


def _measured_radius(radius: float, sigma: float, bright: bool) -> tuple[float, float]:
    patch = _blurred_disc(radius, sigma, bright)
    e = Ellipse(80.3, 80.3, radius + 0.5, radius + 0.5, 0.0)
    pts, _, blur = edges.edge_points(patch, (0, 0), e, -1 if bright else +1, 5.0)
    return float(np.hypot(pts[:, 0] - 80.3, pts[:, 1] - 80.3).mean()), float(np.median(blur))


@pytest.mark.parametrize("sigma", [0.7, 1.5, 2.5])
def test_blur_no_longer_shrinks_the_radii(sigma: float) -> None:
    rim, hole = 17.6, 7.3  # the ring at 600 mm, in px
    seen_rim, blur = _measured_radius(rim, sigma, True)
    seen_hole, _ = _measured_radius(hole, sigma, False)
    (fixed_rim, fixed_hole), est = edges.unblur_radii((seen_rim, seen_hole), blur)
    assert est == pytest.approx(np.hypot(sigma, edges.PRE_BLUR_PX), rel=0.15)
    assert abs(fixed_hole - hole) < 0.2 and abs(fixed_rim - rim) < 0.2
    if sigma >= 1.5:  # the uncorrected hole is measurably too small
        assert hole - seen_hole > 0.25
        assert abs(fixed_hole - hole) < 0.5 * (hole - seen_hole)


def test_a_narrow_dark_band_before_brighter_skin_does_not_pull_the_rim_in(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The ring (200), a black band 2.5 px wide (10), then skin (100), blurred by 1 px and the
    search's own 1 px: the skin's rising edge sits within two blur widths of the rim's."""
    h, c, radius = 160, 80.3, 25.0
    yy, xx = np.mgrid[0:h, 0:h]
    r = np.hypot(xx - c, yy - c)
    img = np.where(r < radius, 200.0, np.where(r < radius + 2.5, 10.0, 100.0)).astype(np.float32)
    patch = cv2.GaussianBlur(cv2.GaussianBlur(img, (0, 0), 1.0), (0, 0), edges.PRE_BLUR_PX)
    e = Ellipse(c, c, radius + 0.5, radius + 0.5, 0.0)

    def measured() -> float:
        pts, _, _ = edges.edge_points(patch, (0, 0), e, -1, 6.0)
        return float(np.hypot(pts[:, 0] - c, pts[:, 1] - c).mean())

    fitted = measured()
    monkeypatch.setattr(edges, "NEIGHBOUR_SHARE", np.inf)  # the plain gradient peak
    peak = measured()
    assert radius - peak > 0.2  # pulled in by the band's far edge
    # What is left is the pixel sampling of a hard-edged disc and its curvature (~0.04 px).
    assert abs(fitted - radius) < 0.1


# --- uncertainty --------------------------------------------------------------------------------
def test_r95_of_known_gaussians() -> None:
    # An isotropic sigma: the chi distribution with 3 dof has its 95th percentile at 2.7955.
    assert r95(np.eye(3) * 0.01) == pytest.approx(0.27955, rel=0.01)
    # One axis only: the two-sided 95 % of a normal, 1.96 sigma.
    assert r95(np.diag([0.04, 0.0, 0.0])) == pytest.approx(0.392, rel=0.01)


def test_correlated_residuals_state_a_larger_uncertainty() -> None:
    rng = np.random.default_rng(1)
    white = rng.standard_normal(400)
    smooth = np.convolve(white, np.ones(6) / 6, mode="same")
    assert correlation_inflation(white) < 1.5
    assert correlation_inflation(smooth) > 4.0


def _annulus_xy() -> tuple[np.ndarray, np.ndarray]:
    """A ring's top face on a 0.5 mm grid, in its own plane, and its places on a 48 x 48 grid."""
    g = np.mgrid[-12:12:0.5, -12:12:0.5].reshape(2, -1).T
    r = np.hypot(g[:, 0], g[:, 1])
    keep = (r > 5) & (r < 12)
    return g[keep], np.argwhere(keep.reshape(48, 48))


def test_rounding_to_the_depth_unit_is_stated_where_it_cannot_average_out() -> None:
    xy, _ = _annulus_xy()
    # One depth, no noise: where in its step the face lies is unknown, uniformly: step / sqrt 12.
    offset_var, tilt_cov = rounding_covariance(np.full(len(xy), 312.3), xy, 1.0, 0.0)
    assert np.sqrt(offset_var) == pytest.approx(12**-0.5, rel=0.001)
    # Its slope is unknown too, in every direction: no direction of the tilt goes unstated.
    assert np.linalg.eigvalsh(tilt_cov)[0] == pytest.approx(np.linalg.eigvalsh(tilt_cov)[1])
    assert tilt_cov[0, 0] > 0
    # A face spread over 6 steps averages the sawtooth out, even without noise; noise over the
    # step smooths it away.
    offset_var, _ = rounding_covariance(312 + 0.2617 * xy[:, 0], xy, 1.0, 0.0)
    assert np.sqrt(offset_var) < 0.02  # the 6 mm span is no whole number of steps: 0.0096
    assert rounding_covariance(np.full(len(xy), 312.3), xy, 1.0, 0.62)[0] < 1e-6
    assert rounding_covariance(np.full(len(xy), 312.3), xy, 0.125, 0.08)[0] < 1e-8  # 1/8 mm
    # Faces at random places in their step, tilted 0-10 deg, rounded to 1 mm after white noise
    # of 0-0.3 mm: the rounding term at the noise the rounded samples allow, with the residuals'
    # own white part, holds the offset and tilt the rounding really moved the fitted plane by
    # (the tilt to within a quarter, where a 1-2 deg face spans under a step and its fit may
    # come out level).
    rng = np.random.default_rng(3)
    design = np.column_stack([np.ones(len(xy)), xy])
    q = xy - xy.mean(axis=0)
    tilt_per_var = float(np.linalg.inv(q.T @ q)[0, 0])
    for noise in (0.0, 0.1, 0.3):
        for tilt in (0.0, 1.0, 2.0, 10.0):
            slope = np.tan(np.radians(tilt))
            err, stated = [], []
            for z0 in rng.uniform(300.0, 301.0, 40):
                true = z0 + slope * xy[:, 0] + noise * rng.standard_normal(len(xy))
                rounded = np.rint(true)
                coef, *_ = np.linalg.lstsq(design, rounded, rcond=None)
                unrounded, *_ = np.linalg.lstsq(design, true, rcond=None)
                fitted = design @ coef
                rms = float(np.sqrt(np.mean((rounded - fitted) ** 2)))
                at = noise_before_rounding(rounded, xy, 1.0, rms, 1.0)
                var, tilt_cov = rounding_covariance(fitted, xy, 1.0, at)
                err.append(coef[:2] - unrounded[:2])
                white = rms * rms / (len(xy) - 3)
                stated.append((var + white, tilt_cov[0, 0] + rms * rms * tilt_per_var))
            e, v = np.sqrt(np.mean(np.square(err), axis=0)), np.sqrt(np.mean(stated, axis=0))
            assert e[0] <= 1.1 * v[0] and e[1] <= 1.25 * v[1] + 1e-3, (noise, tilt, e, v)


def test_the_noise_under_rounded_depth_is_read_from_how_the_steps_mix() -> None:
    # Correlated noise (a stereo window's width) on a face at 0-2 deg, rounded to 1 mm. The rms
    # alone allows no noise at all below 0.5 mm (rounding a face split over two steps adds up to
    # step^2 / 4), which states a face-on ring near 0.29 mm along the ray. How the steps mix
    # where the plane crosses from one to the next shows the noise; its bound never exceeds it.
    xy, pix = _annulus_xy()
    rng = np.random.default_rng(5)
    design = np.column_stack([np.ones(len(xy)), xy])
    for noise in (0.1, 0.3, 0.4):
        bounds, floors = [], []
        for k in range(24):
            field = cv2.GaussianBlur(rng.standard_normal((48, 48)), (0, 0), 1.5)
            e = noise * field[pix[:, 0], pix[:, 1]] / field.std()
            tilt = np.tan(np.radians(k % 3))
            rounded = np.rint(rng.uniform(300.0, 301.0) + tilt * xy[:, 0] + e)
            coef, *_ = np.linalg.lstsq(design, rounded, rcond=None)
            res = rounded - design @ coef
            rms = float(np.sqrt(np.mean(res**2)))
            tau = depth_inflation(pix[:, 1].astype(float), pix[:, 0].astype(float), res)
            bounds.append(noise_before_rounding(rounded, xy, 1.0, rms, tau))
            floors.append(np.sqrt(max(rms * rms - 0.25, 0.0)))
        assert max(bounds) <= noise, (noise, bounds)
        if noise >= 0.3:
            assert np.median(bounds) >= max(0.5 * noise, 2.0 * np.median(floors)), (bounds, floors)
    # Where the samples cannot tell the noise from the plane, the rms's bound stays: depth off
    # the unit's grid (averaged or resampled; a tilted face, which would allow 0.035 mm if taken
    # as rounded), pixels on one line, and input that is not finite.
    tilted = 300.3 + 0.1 * xy[:, 0] + 0.05 * rng.standard_normal(len(xy))
    assert noise_before_rounding(tilted, xy, 1.0, 0.05, 1.0) == 0.0
    line = np.column_stack([xy[:, 0], 2.0 * xy[:, 0]])
    on_line = np.rint(300.4 + 0.05 * line[:, 0] + 0.1 * rng.standard_normal(len(xy)))
    assert noise_before_rounding(on_line, line, 1.0, 0.3, 1.0) == 0.0
    assert noise_before_rounding(np.where(xy[:, 0] > 0, np.nan, on_line), xy, 1.0, 0.3, 1.0) == 0
    assert noise_before_rounding(on_line, xy, 1.0, 0.3, float("nan")) == 0.0


def test_disparity_steps_are_stated_on_the_grid_of_whole_steps() -> None:
    xy, _ = _annulus_xy()
    scale = 440.0 * 75.0 * 8  # 400P, 3 bits: 1.14 mm steps at 560 mm
    z = np.full(len(xy), 560.0)
    on_grid = np.rint(scale / np.rint(scale / z) * 8) / 8  # one frame, then the 1/8 mm unit
    offset_var, tilt_cov, step = disparity_rounding(on_grid, z, xy, scale, 0.125, 1.0)
    assert step == pytest.approx(560.0**2 / scale)
    # One depth and no noise: where in its step the face lies is unknown, step / sqrt 12.
    assert np.sqrt(offset_var) == pytest.approx(step / 12**0.5, rel=0.01)
    assert np.all(np.isfinite(tilt_cov))
    # Noise of a step and more smooths the steps away; the rms's bound says so off the grid too.
    rng = np.random.default_rng(2)
    noisy = scale / np.rint(scale / (z + 1.5 * step * rng.standard_normal(len(z))))
    assert disparity_rounding(noisy, z, xy, scale, 0.125, 1.0)[0] < 1e-6 * step**2
    # Nothing to state where the grid is not known or finer than the unit.
    assert disparity_rounding(on_grid, z, xy, 0.0, 0.125, 1.0)[2] == 0.0
    assert disparity_rounding(on_grid, z, xy, scale, 2.0, 1.0)[0] == 0.0
    # A plane behind the camera is refused, not stated as nothing; zero depth is on no grid.
    with pytest.raises(ValueError, match="in front of the camera"):
        disparity_rounding(on_grid, np.where(xy[:, 0] > 0, -z, z), xy, scale, 0.125, 1.0)
    assert not on_disparity_grid(np.array([0.0, np.nan]), scale, 0.125).any()
    # Extended disparity's half-size matching: steps taken twice as coarse within its range.
    grid = MODES["oneshot"].disparity_grid(880.0, 75.0)
    assert grid.coarse_within_mm == pytest.approx(880.0 * 75.0 / 96)
    assert grid.scale_at(400.0) == grid.scale_mm / 2 and grid.scale_at(700.0) == grid.scale_mm


def test_a_face_on_ring_in_whole_millimetre_depth_is_not_published_over_confident() -> None:
    # A take in whole millimetres (an older driver, or another source): the face-on ring's top
    # face rounds one way, off along the ray, where its plane's residuals alone state a small
    # r95 (at 315 mm, which 800P no longer matches: 0.17-0.19 mm off inside a stated 0.057 mm).
    # Now the rounding is stated, and named where it refuses.
    for distance, refused in ((355.0, True), (355.8, False)):
        url = f"sim://?seed=2&rings=1&tilt_deg=0&distance_mm={distance}&clock=virtual"
        with camera_for_url(url, clock=VirtualClock()) as cam:
            gray, depth = cam.acquire("static_quality")
            intr = cam.intrinsics
        mm = np.rint(depth.depth * intr.mm_per_unit()).astype(np.uint16)
        res = locate_pair(gray, replace(depth, depth=mm), replace(intr, depth_scale=1000.0))
        assert depth.truth is not None
        truth = depth.truth.markers[0]
        if refused:
            assert res.markers == ()
            assert any("depth rounded to 1 mm" in r.reason for r in res.rejected)
        else:
            (pose,) = res.markers
            err = float(np.linalg.norm(np.subtract(pose.entry_point_mm, truth.entry_point_mm)))
            assert err <= pose.r95_mm and pose.quality["depth_rounding_mm"] > 0.05
        # The same frame in the driver's 1/8 mm: nothing to state, and the ring is published.
        fine = locate_pair(gray, depth, intr)
        assert len(fine.markers) == 1 and fine.markers[0].quality["depth_rounding_mm"] < 0.01


@pytest.mark.parametrize(("seed", "distance"), [(210, 549.88), (217, 524.367), (223, 489.605)])
def test_one_frames_disparity_steps_are_stated_where_the_matcher_is_better_than_the_sim(
    seed: int, distance: float
) -> None:
    # dynamic_fast: one 400P frame, 3 fractional bits, so depth comes in steps of 0.9-1.1 mm at
    # these distances. With a tenth of the simulator's matching noise (0.02 px) a face-on ring's
    # top face is a staircase, and its plane lies up to half a step off with residuals that do
    # not show it: without the term these rings were published 0.13-0.18 mm off along the ray
    # outside an r95 of 0.09-0.11 mm. Stated, each is inside its r95 or refused, with the steps
    # named.
    url = f"sim://?seed={seed}&rings=3&distance_mm={distance}&tilt_deg=0&depth_noise=0.1"
    with camera_for_url(url + "&clock=virtual", clock=VirtualClock()) as cam:
        gray, depth = cam.acquire("dynamic_fast")
        intr = cam.intrinsics
    assert depth.truth is not None
    res = locate_pair(gray, depth, intr)
    assert len(res.markers) >= 2
    for pose in res.markers:
        err = min(
            float(np.linalg.norm(np.subtract(pose.entry_point_mm, t.entry_point_mm)))
            for t in depth.truth.markers
        )
        assert err <= pose.r95_mm, (err, pose.r95_mm)
        grid = MODES["dynamic_fast"].disparity_grid(intr.fx, intr.baseline_mm)
        step = pose.entry_point_mm[2] ** 2 / grid.scale_at(pose.entry_point_mm[2])
        assert pose.quality["depth_step_mm"] == pytest.approx(step, rel=0.05)
    # The face-on centre ring states the staircase: published with it, or refused naming it.
    named = [r.reason for r in res.rejected if "uncertain" in r.reason]
    stated = [p for p in res.markers if p.quality["depth_rounding_mm"] > 0.1]
    assert all("disparity steps of" in r for r in named) and len(named) + len(stated) >= 1
    # With the baseline unknown (an older take) nothing is stated, and the centre ring, face-on,
    # is published outside its r95.
    blind = locate_pair(gray, depth, replace(intr, baseline_mm=0.0))
    assert all(p.quality["depth_step_mm"] == intr.mm_per_unit() for p in blind.markers)
    assert any(
        min(np.linalg.norm(np.subtract(p.entry_point_mm, t.entry_point_mm)) for t in truth)
        > p.r95_mm
        for p, truth in ((p, depth.truth.markers) for p in blind.markers)
    )


def test_a_matchers_bias_on_the_top_face_is_stated_along_the_line_of_sight() -> None:
    # stereo=matched: depth from a real block matcher, whose sub-pixel estimate on the ring's
    # narrow top face is off by a tenth of a pixel or more (0.25 mm at 380 mm), the same in every
    # averaged frame, and no IR pair to measure the face on. Gates lifted but for the geometry,
    # so each ring gives a pose either way.
    url = "sim://?seed=7&rings=3&distractors=0&distance_mm=380&tilt_deg=30&clock=virtual"
    gray, depth, intr = _pair(url + "&stereo=matched")
    assert depth.truth is not None and intr.matching_bias_px == MATCHED_BIAS_PX  # type: ignore[attr-defined]
    depth = replace(depth, pair=None)  # as the OAK driver and takes deliver it (test_pair.py)
    lifted = PipelineConfig(
        limits=GateLimits(max_r95_mm=99.0, height_tolerance_mm=99.0, flat_sigmas=0.0)
    )
    stated = locate_pair(gray, depth, intr, lifted)
    blind = locate_pair(gray, depth, replace(intr, matching_bias_px=0.0), lifted)  # type: ignore[type-var]
    assert len(stated.markers) == len(blind.markers) == 3
    grid = MODES["static_balance"].disparity_grid(intr.fx, intr.baseline_mm)  # type: ignore[attr-defined]
    outside = []
    for s, b in zip(stated.markers, blind.markers, strict=True):
        assert s.entry_point_mm == b.entry_point_mm  # a statement about the pose, not a change
        truth = min(
            depth.truth.markers,
            key=lambda t: np.linalg.norm(np.subtract(t.entry_point_mm, s.entry_point_mm)),
        )
        err = float(np.linalg.norm(np.subtract(s.entry_point_mm, truth.entry_point_mm)))
        ray = np.array(s.entry_point_mm) / np.linalg.norm(s.entry_point_mm)
        cs, cb = np.array(s.cov_mm2), np.array(b.cov_mm2)
        assert ray @ cs @ ray > ray @ cb @ ray + 0.02  # sigma 0.25 mm along the ray, squared
        # Across the ray (the gray edges' part) it adds little.
        across = np.cross(ray, [0.0, 1.0, 0.0])
        across /= np.linalg.norm(across)
        assert across @ cs @ across < 1.5 * (across @ cb @ across) + 0.005
        z = s.top_centre_mm[2]  # type: ignore[index]
        bias = s.quality["matching_bias_mm"]
        assert (
            0.7 * MATCHED_BIAS_PX * grid.depth_per_px(z)
            < bias
            <= MATCHED_BIAS_PX * grid.depth_per_px(z)
        )
        assert err <= s.r95_mm  # type: ignore[operator]
        outside.append(err > b.r95_mm)  # type: ignore[operator]
    assert sum(outside) >= 2  # stated as noise alone, the tilted rings' poses miss their r95
    # At the bench's far end the same matcher's bias alone is over the gate, and the reason says so.
    far_url = "sim://?seed=7&rings=3&distractors=0&distance_mm=520&tilt_deg=10&clock=virtual&stereo=matched"
    gray, depth, intr = _pair(far_url)
    depth = replace(depth, pair=None)
    res = locate_pair(
        gray,
        depth,
        intr,
        PipelineConfig(limits=GateLimits(height_tolerance_mm=99.0, flat_sigmas=0.0)),
    )
    assert not res.markers
    uncertain = [r.reason for r in res.rejected if r.reason.startswith("uncertain")]
    assert uncertain and all(
        "matcher's bias 0.3" in r or "matcher's bias 0.4" in r for r in uncertain
    )


def test_every_pose_states_a_covariance_and_errors_mostly_fall_inside() -> None:
    inside = total = 0
    with camera_for_url(SCENE.replace("seed=5", "seed=6"), clock=VirtualClock()) as cam:
        for _ in range(4):
            gray, depth = cam.acquire("static_balance")
            res = locate_pair(gray, depth, cam.intrinsics)
            assert depth.truth is not None and len(res.markers) == 2
            for m in res.markers:
                cov = np.array(m.cov_mm2)
                assert cov.shape == (3, 3) and np.allclose(cov, cov.T)
                assert np.all(np.linalg.eigvalsh(cov) > 0)
                assert m.r95_mm is not None and 0 < m.r95_mm <= 0.5
                err = min(
                    float(np.linalg.norm(np.subtract(m.entry_point_mm, t.entry_point_mm)))
                    for t in depth.truth.markers
                )
                inside += err <= m.r95_mm
                total += 1
    assert inside >= total - 1  # 95 % radii: at most one of eight outside


def _shaded_fillet(k: float, d: float, x: np.ndarray) -> np.ndarray:
    """Brightness across a rounded edge of unit radius, found by tracing the arc (not by the
    closed form under test): the arc at angle a lands at x_p(a) with Lambertian brightness b(a);
    the top face is 1 and what lies beyond the silhouette is ``d``."""
    end = np.arctan2(1.0, -k) if k < 0 else np.pi / 2
    a = np.linspace(0.0, end, 4001)
    xp = -1 + np.sin(a) + k * (1 - np.cos(a))
    b = np.cos(a) + k * np.sin(a)
    return np.where(x < xp[0], 1.0, np.where(x > xp[-1], d, np.interp(x, xp, b)))


@pytest.mark.parametrize("k", [-1.0, -0.5, 0.0, 0.3])
@pytest.mark.parametrize("d", [0.05, 0.4])
def test_the_fillet_model_puts_the_edge_where_a_blurred_shaded_arc_has_its_gradient(
    k: float, d: float
) -> None:
    x = np.linspace(-8.0, 8.0, 16001)
    dx = x[1] - x[0]
    seen = _shaded_fillet(k, d, x)
    model = -float(fillet.edge_shift(np.array([k]), d)[0])
    # The closed form is the step of equal area ...
    assert model == pytest.approx(-8.0 + float(np.sum((seen - d) / (1 - d))) * dx, abs=2e-3)
    # ... and where the edge search finds the gradient once a blur of 1-2 fillet radii (a 0.4 mm
    # fillet at 400 mm is 0.8 px; the search's own pre-blur is 1 px) has spread it.
    for sigma in (1.0, 2.0):
        blurred = cv2.GaussianBlur(
            seen[None, :], (0, 0), sigma / dx, borderType=cv2.BORDER_REPLICATE
        )[0]
        grad = -np.gradient(blurred, dx)
        assert x[np.argmax(grad)] == pytest.approx(model, abs=0.03), sigma
    # Seen straight down the edge moves in by 1 - pi/4 of the radius, against a black surround.
    assert fillet.edge_shift(np.array([0.0]), 0.0)[0] == pytest.approx(1 - np.pi / 4)


def test_rounded_edges_at_either_end_of_their_range_stay_inside_r95(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """At 40 degrees a 0.5 mm fillet pulls the uncorrected centre toward the camera by about
    0.2 mm; corrected for the middle of the range, what is left lies inside each pose's r95,
    for sharp edges as for the roundest."""

    def errors(fillet_mm: float) -> list[tuple[float, float, float]]:
        url = (
            f"sim://?seed=8&rings=2&distractors=0&tilt_deg=40&distance_mm=420&fillet_mm={fillet_mm}"
        )
        gray, depth, intr = _pair(url + "&clock=virtual")
        res = locate_pair(gray, depth, intr)
        assert depth.truth is not None and len(res.markers) == 2, [r.reason for r in res.rejected]
        out = []
        for m in res.markers:
            t = min(
                depth.truth.markers,
                key=lambda t: np.linalg.norm(np.subtract(m.entry_point_mm, t.entry_point_mm)),
            )
            n = np.array(t.normal)
            top = np.array(t.entry_point_mm) + 3.0 * n
            toward = -top / np.linalg.norm(top)
            toward -= (toward @ n) * n
            err = np.subtract(m.entry_point_mm, t.entry_point_mm)
            assert m.r95_mm is not None
            out.append(
                (float(np.linalg.norm(err)), float(err @ toward / np.linalg.norm(toward)), m.r95_mm)
            )
        return out

    for fillet_mm in (0.0, 0.5):
        for err, _, radius in errors(fillet_mm):
            assert err <= radius, fillet_mm
    corrected = [toward for _, toward, _ in errors(0.5)]
    monkeypatch.setattr(fillet, "correction_mm", lambda: (0.0, 0.0))
    uncorrected = [toward for _, toward, _ in errors(0.5)]
    assert min(uncorrected) > 0.1  # toward the camera, as the model says
    # The correction for a 0.25 mm fillet takes about half of it back, ring by ring.
    for before, after in zip(uncorrected, corrected, strict=True):
        assert 0.04 < before - after < 0.2


# --- one entry point per frame pair --------------------------------------------------------------
def test_locate_pair_takes_speckle_from_the_frames_and_refuses_mixed_pairs() -> None:
    gray, depth, intr = _pair(SCENE, "oneshot")
    res = locate_pair(gray, depth, intr)  # type: ignore[arg-type]
    assert len(res.markers) == 2 and res.proposals
    mixed = DepthFrame(depth.depth, depth.seq, depth.stamp_ns, "static_fast")
    with pytest.raises(BadFrame, match="oneshot"):
        locate_pair(gray, mixed, intr)  # type: ignore[arg-type]


@pytest.mark.slow
def test_daemon_on_a_oneshot_take_publishes_oneshot_with_the_poses_of_locate(
    tmp_path: Path,
) -> None:
    take = tmp_path / "take"
    with camera_for_url(SCENE) as cam, TakeWriter(take, cam.intrinsics, "cam0") as w:
        for i in range(3):
            w.write(i, *cam.acquire("oneshot"))
    out = subprocess.run(
        [sys.executable, "-m", "ringlocd", "locate", "--source", str(take), "--format", "jsonl"],
        capture_output=True,
        text=True,
        check=True,
    )
    by_index = {d["index"]: d for d in map(json.loads, out.stdout.splitlines())}
    d = DaemonProcess(f"replay://{take}?pace=fast&loop=1", camera_id="cam0")  # default mode
    try:
        d.wait_ready()
        inbox: queue.Queue[bytes] = queue.Queue()
        with client(d.port) as s:
            sub = s.declare_subscriber(
                "ringloc/cam0/poses", lambda sample: inbox.put(sample.payload.to_bytes())
            )
            msgs = [json.loads(inbox.get(timeout=30)) for _ in range(3)]
            sub.undeclare()
    finally:
        d.terminate()
    # A looping replay keeps its sequence numbers rising, so frames are matched by their poses:
    # each published frame is, bit for bit, one that locate printed.
    wanted = [sorted(m["entry_point_mm"] for m in f["markers"]) for f in by_index.values()]
    assert all(len(w) == 2 for w in wanted)
    for msg in msgs:
        assert msg["mode"] == "oneshot"
        assert all(m["r95_mm"] > 0 and len(m["cov_mm2"]) == 3 for m in msg["markers"])
        assert sorted(m["entry_point_mm"] for m in msg["markers"]) in wanted


def test_robustness_matrix_covers_every_axis_and_one_cell_runs(tmp_path: Path) -> None:
    names = [c.name for c in robustness.cells()]
    for axis, levels in AXES.items():
        assert all(f"{axis}={lv}" in names for lv in levels)
    assert "mixed=random" in names and "mode=oneshot" in names
    report = robustness.run(1, 2, tmp_path, progress=False, only="nominal", workers=1)
    cell = report["cells"]["nominal=-"]
    assert cell["truth"] == 6 and cell["recall"] is not None and cell["recall"] >= 0.5
    assert cell["false_positives"] == 0
    # The along-ray split of the error: every found pose gives its component and z-score, and
    # the cell's figures are their mean and rms.
    scenes = json.loads((tmp_path / "robustness.json").read_text())["scenes"]["nominal=-"]
    along = [a for s in scenes for a in s["along_mm"]]
    z = np.array([v for s in scenes for v in s["along_z"]])
    assert len(along) == len(z) == round(cell["recall"] * cell["truth"])
    assert cell["along_bias_mm"] == pytest.approx(np.mean(along))
    assert cell["along_z_rms"] == pytest.approx(np.sqrt(np.mean(z**2)))
    assert "nominal=-" in robustness.text(report)
    # Its frames carry the IR pair, as the device's do, and rejections are counted by kind.
    assert all(s["url"].endswith("&pair=1") for s in scenes)
    assert all(not any(c.isdigit() for c in k) for s in scenes for k in s["rejections"])


def test_rejections_are_counted_by_kind_not_by_their_figures() -> None:
    key = robustness.reason_key
    assert key("height 0.19 mm from skin to top face, expected 3.0 ± 1.0") == "height"
    assert key("uncertain: r95 0.75 mm > 0.50 (edges rms 0.177 mm)") == "uncertain"
    assert key("too few depth points on the top face (0 < 40)") == "too few depth"
    assert key("outer radius 12.91 mm, expected 12.0 ± 0.61") == "outer radius"


def test_the_along_ray_error_is_signed_away_from_the_camera_and_scored_on_the_ray() -> None:
    truth = (30.0, -40.0, 400.0)
    ray = np.array(truth) / np.linalg.norm(truth)
    # 0.2 mm beyond the truth on its line of sight, plus 0.5 mm across it (which must not count);
    # the covariance has sigma 0.1 mm along the ray and 1 mm across.
    across = np.cross(ray, [1.0, 0.0, 0.0])
    across /= np.linalg.norm(across)
    pose = tuple(np.array(truth) + 0.2 * ray + 0.5 * across)
    cov = 0.01 * np.outer(ray, ray) + (np.eye(3) - np.outer(ray, ray))
    a, z = robustness._along_ray(pose, truth, tuple(map(tuple, cov)))
    assert a == pytest.approx(0.2) and z == pytest.approx(2.0)
    a, z = robustness._along_ray(tuple(np.array(truth) - 0.3 * ray), truth, None)
    assert a == pytest.approx(-0.3) and z is None


def test_coverage_is_judged_by_its_exact_interval() -> None:
    from ringlocd.bench.matching import share_interval

    lo, hi = share_interval(18, 18)
    assert hi == 1.0 and lo == pytest.approx(0.025 ** (1 / 18), abs=1e-6)  # closed form at k = n
    lo, hi = share_interval(5, 10)
    assert (lo, hi) == pytest.approx((0.1871, 0.8129), abs=1e-4)  # the published table's row
    assert share_interval(0, 5)[1] == pytest.approx(1 - 0.025 ** (1 / 5), abs=1e-6)
    with pytest.raises(ValueError, match="3 of 2"):
        share_interval(3, 2)
    # 18 of 18 is consistent with 0.90-0.99; 12 of 18 is not, nor is 1060 of 1061.
    passes = robustness._passes
    base = {"recall": 1.0, "false_positives": 0, "err_p95_mm": 0.1}
    base |= {"mdm_near_mm": None, "mdm_far_mm": None}
    for k, n, ok in ((18, 18, True), (12, 18, False), (1060, 1061, False), (1030, 1061, True)):
        cell = {**base, "coverage": k / n, "coverage_ci": share_interval(k, n)}
        assert passes(cell)["coverage"] is ok, (k, n)


def test_edge_fattening_bleeds_across_a_step_but_leaves_a_steep_plane_alone() -> None:
    from ringlocd.drivers.sim.variation import fatten

    u = np.arange(60, dtype=float)
    plane = np.tile(400.0 + 1.0 * u, (40, 1))  # 1 mm per pixel: a plane seen at about 60 deg
    valid = np.ones(plane.shape, dtype=bool)
    out, _ = fatten(plane, valid, 3, 1.5)
    assert np.array_equal(out, plane)  # a continuous surface: block matching follows it
    step = np.where(u < 30, 400.0, 410.0) * np.ones((40, 1))  # a 10 mm step at u = 30
    out, _ = fatten(step, valid, 3, 1.5)
    assert np.all(out[:, 30:33] == 400.0)  # the near side spreads 3 px over the far side
    assert np.all(out[:, 34:] == 410.0) and np.all(out[:, :30] == 400.0)


def test_edge_fattening_leaves_a_steep_face_beside_a_wall_on_its_own_plane() -> None:
    """A ring's top face seen at 45 deg, ending in a 3 mm wall down to the skin: the face's own
    pixels near the wall keep their depth (only the skin beyond the wall takes the face's)."""
    from ringlocd.drivers.sim.variation import fatten

    u = np.arange(60, dtype=float)
    face = 400.0 + 0.6 * u  # 0.6 mm per pixel, more than jump / px = 0.5: the old bug's regime
    z = np.tile(np.where(u < 30, face, face + 3.0), (40, 1))
    valid = np.ones(z.shape, dtype=bool)
    out, _ = fatten(z, valid, 3, 1.5)
    assert np.array_equal(out[:, :30], z[:, :30])  # the near face is followed without bias
    assert np.all(out[:, 30:33] < z[:, 30:33] - 2.0)  # the far side takes the near depth
    assert np.array_equal(out[:, 34:], z[:, 34:])


def test_rings_nearer_than_the_stereo_search_reaches_get_no_depth_and_a_reason_that_says_so() -> (
    None
):
    """The OAK-D Pro's extended disparity searches 190 px: on the 800P grid nothing nearer than
    f B / 190 (347 mm) is matched, on 400P's half-size grid nothing nearer than half that. The
    simulator's depth model delivered depth there until stop 31, which the device would not."""
    url = "sim://?seed=1&rings=3&distractors=0&distance_mm=320&tilt_deg=10"
    with camera_for_url(url, clock=VirtualClock()) as cam:
        far_only = cam.acquire("static_balance")
        half = cam.acquire("dynamic_fast")
        intr = cam.intrinsics
    nearest = MODES["static_balance"].disparity_grid(intr.fx, intr.baseline_mm).nearest_mm
    assert nearest == pytest.approx(intr.fx * intr.baseline_mm / 190)
    assert MODES["dynamic_fast"].disparity_grid(intr.fx, intr.baseline_mm).nearest_mm == (
        pytest.approx(nearest / 2)
    )
    z = far_only[1].depth[far_only[1].depth > 0] * intr.mm_per_unit()
    assert z.min() > nearest - 1.0  # the last matched disparity, plus its noise
    assert np.mean(half[1].depth > 0) > 0.8  # 400P matches the whole scene
    result = locate_pair(*far_only, intr)
    assert not result.markers and len(result.rejected) == 3
    for r in result.rejected:
        assert f"finds nothing nearer than {nearest:.0f} mm" in r.reason, r.reason
