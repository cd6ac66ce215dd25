"""The simulated speckle camera: determinism, noise statistics, truth, timing, physics."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from ringlocd import geometry as g
from ringlocd.clock import VirtualClock
from ringlocd.drivers import camera_for_url
from ringlocd.drivers.sim.params import SimParams
from ringlocd.drivers.sim.render import BASELINE_MM, INTRINSICS, Renderer, depth_sigma_mm
from ringlocd.drivers.sim.scene import build_scene
from ringlocd.errors import ConfigError
from ringlocd.frames import Truth
from ringlocd.modes import MODES

from .conftest import SIM_URL


def _pair(url: str, mode: str = "static_balance") -> tuple[np.ndarray, np.ndarray, Truth]:
    with camera_for_url(url, clock=VirtualClock()) as cam:
        gray, depth = cam.acquire(mode)
    assert depth.truth is not None
    return gray.image, depth.depth, depth.truth


def test_same_seed_same_bits_other_seed_other_scene() -> None:
    g1, d1, t1 = _pair(SIM_URL)
    g2, d2, t2 = _pair(SIM_URL)
    assert np.array_equal(g1, g2) and np.array_equal(d1, d2) and t1 == t2
    g3, _, t3 = _pair(SIM_URL.replace("seed=3", "seed=4"))
    assert not np.array_equal(g1, g3) and t1 != t3


def _patch_residual_std(depth: np.ndarray, v0: int, u0: int, half: int = 20) -> float:
    """Std (mm) of valid depth about a quadratic surface fitted over a (2*half)^2 skin patch."""
    patch = depth[v0 - half : v0 + half, u0 - half : u0 + half] * INTRINSICS.mm_per_unit()
    vv, uu = np.mgrid[-half:half, -half:half].astype(float)
    ok = patch > 0
    a = np.column_stack(
        [np.ones(ok.sum()), uu[ok], vv[ok], uu[ok] ** 2, uu[ok] * vv[ok], vv[ok] ** 2]
    )
    coef, *_ = np.linalg.lstsq(a, patch[ok], rcond=None)
    return float(np.std(patch[ok] - a @ coef))


@pytest.mark.parametrize("distance", [360.0, 400.0, 600.0])
def test_depth_noise_matches_the_model(distance: float) -> None:
    # A skin patch away from the rings, tilted so the true depth spans several steps: then the
    # rounding to the unit acts as uniform noise of variance step^2 / 12 and adds to the model's.
    # (Oneshot matches on 800P, which finds nothing nearer than 347 mm: no nearer patch.)
    mode = MODES["oneshot"]
    url = f"sim://?seed=5&rings=0&distance_mm={distance}&tilt_deg=30&clock=virtual"
    with camera_for_url(url) as cam:
        _, depth = cam.capture_oneshot(mode)
    measured = _patch_residual_std(depth.depth, 400, 640)
    sigma = float(depth_sigma_mm(distance, mode))
    expected = np.sqrt(sigma**2 + INTRINSICS.mm_per_unit() ** 2 / 12.0)
    assert measured == pytest.approx(expected, rel=0.2)
    assert sigma >= 0.25 * (distance / 400.0) ** 2  # the floor for one frame


def test_averaging_frames_reduces_depth_noise() -> None:
    url = "sim://?seed=5&rings=0&distance_mm=600&tilt_deg=30&clock=virtual"
    with camera_for_url(url) as cam:
        one = _patch_residual_std(cam.capture_oneshot("oneshot")[1].depth, 400, 640)
        eight = _patch_residual_std(cam.acquire("static_quality")[1].depth, 400, 640)
    assert eight < 0.6 * one
    for m in MODES.values():
        assert depth_sigma_mm(400.0, m) <= depth_sigma_mm(400.0, MODES["oneshot"]) * 2.0


def _ring_heights(
    points: np.ndarray, centre: np.ndarray, axis: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    rel = points - centre
    h = rel @ axis
    radial = np.linalg.norm(rel - h[:, None] * axis, axis=1)
    return h, radial


@pytest.mark.parametrize(
    "layout", [{}, {"gap_mm": 1.0, "surround": False, "distractors": 1}], ids=["slots", "close"]
)
def test_truth_matches_the_rendered_geometry(layout: dict[str, object]) -> None:
    params = SimParams(seed=2, rings=3, tilt_deg=30.0, **layout)  # type: ignore[arg-type]
    scene = build_scene(params)
    renderer = Renderer(scene)
    hits = renderer.hits(np.zeros(3))
    pts = hits.points.reshape(-1, 3)[np.isfinite(hits.t.ravel())]
    truth = scene.truth()
    assert len(truth.markers) == 3
    for m in truth.markers:
        h, radial = _ring_heights(pts, np.array(m.entry_point_mm), np.array(m.normal))
        floor = radial < g.RING.hole_radius_mm - 1.0
        top = (radial > g.RING.hole_radius_mm + 1.0) & (radial < g.RING.outer_radius_mm - 1.0)
        top &= np.abs(h) < 10
        assert floor.sum() > 50 and top.sum() > 500
        assert np.abs(h[floor]).max() < 0.01  # the skin seen through the hole is at the entry point
        assert np.abs(h[top] - g.RING.height_mm).max() < 0.01  # the top face is 3 mm above it
        assert np.linalg.norm(m.normal) == pytest.approx(1.0)
        assert m.normal[2] < 0  # the normal points from the skin toward the camera


def _rim(p: object, radius: float, n: int = 1440) -> np.ndarray:
    """Points of a footprint's rim: the circle of ``radius`` about a Placement's centre, in the
    plane its axis is normal to."""
    t = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    e1, e2 = p.e1, p.e2  # type: ignore[attr-defined]
    return p.centre + radius * (np.cos(t)[:, None] * e1 + np.sin(t)[:, None] * e2)  # type: ignore[attr-defined,no-any-return]


def _edge_to_edge(a: object, ra: float, b: object, rb: float) -> float:
    ra_pts, rb_pts = _rim(a, ra), _rim(b, rb)
    return float(np.min(np.linalg.norm(ra_pts[:, None, :] - rb_pts[None, :, :], axis=2)))


REACH = {"sticker": g.STICKER_OUTER_RADIUS_MM, "electrode": g.ELECTRODE_RADIUS_MM}


@pytest.mark.parametrize("surround", [False, True])
@pytest.mark.parametrize("gap", [1.0, 4.0])
def test_close_objects_lie_the_gap_apart_edge_to_edge(surround: bool, gap: float) -> None:
    """With gap_mm each object's neighbour in its row is that far from its footprint, rim to rim
    on the skin (the ring's rim, or its surround's; a sticker beside an electrode), no
    look-alike comes nearer a ring."""
    params = SimParams(seed=3, rings=3, distractors=2, surround=surround, gap_mm=gap, tilt_deg=20.0)
    scene = build_scene(params)
    ring_reach = g.SURROUND_OUTER_RADIUS_MM if surround else g.RING.outer_radius_mm
    reach = {"ring": ring_reach, **REACH}
    ring0, ring1, ring2, sticker, electrode = scene.placements
    pairs = [(ring0, ring1), (ring0, ring2), (sticker, electrode)]
    for a, b in pairs:
        assert _edge_to_edge(a, reach[a.kind], b, reach[b.kind]) == pytest.approx(gap, abs=0.02)
    for ring in (ring0, ring1, ring2):
        for look in (sticker, electrode):
            assert _edge_to_edge(ring, ring_reach, look, reach[look.kind]) >= gap - 0.05


@pytest.mark.parametrize("surround", [False, True])
@pytest.mark.parametrize("gap", [0.0, 0.3, 1.0])
def test_each_footprint_stays_its_tangent_plane_however_close_its_neighbours(
    surround: bool, gap: float
) -> None:
    """Under each object the skin is pressed flat onto its tangent plane, however near the next
    one lies (its own flat margin and blend then reach into this footprint)."""
    params = SimParams(seed=3, rings=3, distractors=2, surround=surround, gap_mm=gap, tilt_deg=20.0)
    scene = build_scene(params)
    ring_reach = g.SURROUND_OUTER_RADIUS_MM if surround else g.RING.outer_radius_mm
    reach = {"ring": ring_reach, **REACH}
    (skin,) = [m for m in scene.meshes if m.material == "skin"]
    for p in scene.placements:
        rel = skin.vertices - p.centre
        height = rel @ p.axis
        under = np.linalg.norm(rel - height[:, None] * p.axis, axis=1) <= reach[p.kind] - 0.1
        assert under.sum() > 100
        assert np.abs(height[under]).max() < 1e-9, p.kind


def test_a_layout_that_runs_off_the_body_or_onto_a_phantom_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"gap_mm=20 lays 6 rings.*past its skin"):
        build_scene(SimParams(rings=6, gap_mm=20.0))
    with pytest.raises(ConfigError, match="phantom"):
        build_scene(SimParams(rings=1, gap_mm=1.0, phantom="plate.json"))


def test_noisy_depth_agrees_with_truth_on_average() -> None:
    _, depth, truth = _pair("sim://?seed=2&rings=3&tilt_deg=30&clock=virtual")
    i = INTRINSICS
    v, u = np.nonzero(depth)
    z = depth[v, u] * i.mm_per_unit()
    pts = np.column_stack([(u - i.cx) / i.fx * z, (v - i.cy) / i.fy * z, z])
    for m in truth.markers:
        h, radial = _ring_heights(pts, np.array(m.entry_point_mm), np.array(m.normal))
        top = (radial > 6.5) & (radial < 10.5) & (np.abs(h) < 10)
        assert abs(np.mean(h[top]) - g.RING.height_mm) < 0.3


@pytest.mark.parametrize("distance", [355.0, 355.4, 355.8])
def test_averaged_depth_of_a_face_on_top_face_is_not_rounded_to_whole_millimetres(
    distance: float,
) -> None:
    # A ring face-on at 355 mm: its top face lies at one depth, and 8 averaged frames leave
    # about 0.1 mm of noise. The mean of those frames rounded back to whole millimetres put the
    # whole face 0.18-0.22 mm off at three such distances (at 315 mm, which 800P no longer
    # matches; the sawtooth of the rounding), each frame rounded to whole millimetres 0.05-0.07
    # mm; in the device's 1/8 mm it is within 0.04 mm.
    url = f"sim://?seed=2&rings=1&tilt_deg=0&distance_mm={distance}&clock=virtual"
    with camera_for_url(url) as cam:
        _, depth = cam.acquire("static_quality")
    i = INTRINSICS
    v, u = np.nonzero(depth.depth)
    z = depth.depth[v, u] * i.mm_per_unit()
    pts = np.column_stack([(u - i.cx) / i.fx * z, (v - i.cy) / i.fy * z, z])
    assert depth.truth is not None
    m = depth.truth.markers[0]
    h, radial = _ring_heights(pts, np.array(m.entry_point_mm), np.array(m.normal))
    top = (radial > 6.5) & (radial < 10.5) & (np.abs(h) < 10)
    assert top.sum() > 1000
    assert abs(float(np.mean(h[top])) - g.RING.height_mm) < 0.04


def test_one_frame_of_depth_comes_from_a_disparity_on_the_matchers_sub_pixel_grid() -> None:
    # dynamic_fast matches one frame on the 400P grid with 3 fractional bits: at 600 mm a
    # disparity step is 1.4 mm of depth, far coarser than the 1/8 mm unit. Each valid pixel's
    # depth must sit on that grid (within what the 1/8 mm rounding moves it: 0.05 of a step here),
    # where depth without the grid would put its fraction anywhere.
    mode = MODES["dynamic_fast"]
    url = "sim://?seed=5&rings=0&distance_mm=600&tilt_deg=30&clock=virtual"
    with camera_for_url(url) as cam:
        _, depth = cam.acquire(mode)
    z = depth.depth[depth.depth > 0] * INTRINSICS.mm_per_unit()
    assert z.size > 10_000
    assert mode.subpixel_bits == 3 and INTRINSICS.baseline_mm == BASELINE_MM
    in_steps = INTRINSICS.fx / mode.depth_scale_px * BASELINE_MM * 2**3 / z
    off_grid = np.abs(in_steps - np.rint(in_steps))
    assert np.mean(off_grid < 0.1) > 0.99
    # The noise before the grid dithers it: the depths spread over many steps, not a few.
    assert np.unique(np.rint(in_steps)).size > 20


def test_each_mode_takes_its_time_on_the_clock() -> None:
    clock = VirtualClock()
    with camera_for_url("sim://?rings=1", clock=clock) as cam:
        for m in MODES.values():
            start = clock.now_ns()
            gray, depth = cam.acquire(m)
            assert depth.stamp_ns - start == pytest.approx(m.acquisition_s * 1e9, abs=1e3)
            gray_s = m.acquisition_s if m.oneshot else m.gray_s  # oneshot: one exposure for both
            assert gray.stamp_ns - start == pytest.approx(gray_s * 1e9, abs=1e3)


def test_breathing_moves_the_body_along_its_normal() -> None:
    url = "sim://?rings=1&breathing_mm=4&breathing_hz=0.25&clock=virtual"
    with camera_for_url(url) as cam:
        truths = []
        for _ in range(8):  # 8 x 0.5 s covers one 4 s breathing period
            gray, depth = cam.acquire("dynamic_fast")
            assert gray.truth is not None and depth.truth is not None
            truths.append(np.array(depth.truth.markers[0].entry_point_mm))
        assert gray.truth.markers[0] != depth.truth.markers[0]  # the body moved between steps
    track = np.array(truths)
    span = np.linalg.norm(track.max(axis=0) - track.min(axis=0))
    assert 6.0 < span <= 8.0 + 1e-6  # peak to peak is at most twice the amplitude


def test_oneshot_gray_carries_the_speckle() -> None:
    clean, _, _ = _pair("sim://?rings=0&clock=virtual", "static_fast")
    with camera_for_url("sim://?rings=0&clock=virtual") as cam:
        speckled = cam.capture_oneshot("oneshot")[0].image

    def high_freq(img: np.ndarray) -> float:
        patch = img[300:500, 500:780].astype(float)
        return float(np.mean(np.abs(patch[1:, :] - patch[:-1, :])) / max(patch.mean(), 1.0))

    assert high_freq(speckled) > 2.0 * high_freq(clean)


def test_matte_surround_is_mostly_invalid_and_skin_mostly_valid() -> None:
    _, depth, truth = _pair("sim://?seed=1&rings=1&surround=1&clock=virtual")
    i = INTRINSICS
    c = np.array(truth.markers[0].entry_point_mm)
    u0, v0 = i.fx * c[0] / c[2] + i.cx, i.fy * c[1] / c[2] + i.cy
    vv, uu = np.mgrid[0 : i.height, 0 : i.width]
    r_px = np.hypot(uu - u0, vv - v0) * c[2] / i.fx  # mm at the ring's distance
    surround = (r_px > g.RING.outer_radius_mm + 1.5) & (r_px < g.SURROUND_OUTER_RADIUS_MM - 1.5)
    skin = (r_px > g.SURROUND_OUTER_RADIUS_MM + 10) & (r_px < g.SURROUND_OUTER_RADIUS_MM + 40)
    assert (depth[surround] > 0).mean() < 0.3
    assert 0.95 < (depth[skin] > 0).mean() < 0.995  # about 1 % random dropouts


# --- stereo=matched: depth from a block matcher run on the rendered IR pair --------------------
def _depth_mm(url: str, mode: str = "static_balance") -> tuple[np.ndarray, Truth]:
    _, depth, truth = _pair(url, mode)
    return depth * INTRINSICS.mm_per_unit(), truth


def _ring_window(truth: Truth, radius_mm: float) -> tuple[slice, slice]:
    """The square of pixels within ``radius_mm`` of the first ring's centre, at its distance."""
    c = np.array(truth.markers[0].entry_point_mm)
    u = round(INTRINSICS.fx * c[0] / c[2] + INTRINSICS.cx)
    v = round(INTRINSICS.fy * c[1] / c[2] + INTRINSICS.cy)
    r = round(radius_mm * INTRINSICS.fx / c[2])
    return slice(v - r, v + r + 1), slice(u - r, u + r + 1)


def test_matched_depth_is_a_matchers_own_and_right_on_a_broad_surface() -> None:
    url = "sim://?seed=2&rings=0&distance_mm=420&tilt_deg=0&clock=virtual"
    model, _ = _depth_mm(url)
    matched, _ = _depth_mm(url + "&stereo=matched")
    again, _ = _depth_mm(url + "&stereo=matched")
    assert np.array_equal(matched, again)  # deterministic, as the whole simulator is
    centre = (slice(250, 550), slice(450, 850))  # the body, clear of the matcher's left band
    a, b = model[centre], matched[centre]
    both = (a > 0) & (b > 0)
    assert both.mean() > 0.95
    assert not np.array_equal(a[both], b[both])  # its errors are the matcher's, not the model's
    # A face seen straight on spans many disparities on the body: the matcher is right there,
    # within 0.05 px (0.12 mm at 420 mm) of the unbiased model.
    assert abs(float(np.median(b[both] - a[both]))) < 0.12


def test_matched_depth_smooths_the_rings_hole_toward_its_top_face() -> None:
    # The ring's 3 mm step is about 1 px of disparity at 450 mm and its hole 20 px across: the
    # matcher's window and its smoothness penalty pull the hole's floor toward the top face.
    # That is the habit the pipeline's height check must live with; the model has none of it.
    url = "sim://?seed=2&rings=1&distractors=0&distance_mm=450&tilt_deg=0&clock=virtual"
    for stereo, lo, hi in (("model", -0.3, 0.3), ("matched", -2.5, -0.4)):
        z, truth = _depth_mm(f"{url}&stereo={stereo}")
        hole = z[_ring_window(truth, 3.0)]
        floor = float(np.median(hole[hole > 0])) - truth.markers[0].entry_point_mm[2]
        assert lo < floor < hi, (stereo, floor)


def test_matched_depth_nearer_than_the_search_range_is_no_depth_of_the_ring() -> None:
    # Extended disparity searches 0-190 px: nearer than about 350 mm on the 800P grid the right
    # camera's match is outside it, and what the matcher returns is not the ring (it is invalid,
    # or a wrong match far behind). On the 400P grid the same ring is in range.
    url = "sim://?seed=2&rings=1&distractors=0&distance_mm=320&tilt_deg=0&clock=virtual&stereo=matched"
    for mode, in_range in (("static_balance", False), ("dynamic_fast", True)):
        z, truth = _depth_mm(url, mode)
        ring = z[_ring_window(truth, 11.0)]
        near = np.abs(ring - truth.markers[0].entry_point_mm[2]) < 10.0
        assert (near.mean() > 0.9) == in_range, (mode, near.mean())


def test_a_400p_pair_holds_only_what_its_half_size_images_hold() -> None:
    # The device matches 400P on half-size images, and that is all of the pair it has: the
    # frame's pair is those images on the output grid, so its finest detail is gone.
    url = "sim://?seed=2&rings=1&distractors=0&distance_mm=420&tilt_deg=0&clock=virtual&stereo=matched"

    def finest(mode: str) -> float:
        with camera_for_url(url, clock=VirtualClock()) as cam:
            _, depth = cam.acquire(mode)
        assert depth.pair is not None and depth.pair[0].shape == INTRINSICS.shape
        left = depth.pair[0][300:500, 500:780].astype(float)
        return float(np.mean(np.abs(np.diff(left, axis=1))) / max(left.mean(), 1.0))

    assert finest("dynamic_fast") < 0.6 * finest("dynamic_balance")


def test_the_depth_model_carries_the_ir_pair_of_its_depth_step_with_pair_on() -> None:
    # The OAK driver's frames always carry the pair; pair=1 gives the depth model's frames the
    # pair the device would have matched, drawn after the depth, so the depth keeps its bits.
    url = "sim://?seed=2&rings=1&distractors=0&distance_mm=450&tilt_deg=0&clock=virtual"
    for mode in ("static_balance", "dynamic_fast"):
        with camera_for_url(url, clock=VirtualClock()) as cam:
            _, plain = cam.acquire(mode)
        with camera_for_url(url + "&pair=1", clock=VirtualClock()) as cam:
            _, paired = cam.acquire(mode)
        assert plain.pair is None and paired.pair is not None
        assert np.array_equal(plain.depth, paired.depth)
        left, right = paired.pair
        assert left.shape == right.shape == INTRINSICS.shape and left.dtype == np.float32
        # The right camera sees the ring's dots f B / z to the left (integer part, by phase
        # correlation of the window round it against the left's).
        assert paired.truth is not None
        rows, cols = _ring_window(paired.truth, 11.0)
        z = paired.truth.markers[0].entry_point_mm[2] - g.RING.height_mm
        expected = INTRINSICS.fx * BASELINE_MM / z
        lo = cols.start - round(expected)
        win = (left[rows, cols].astype(np.float64), right[rows, lo : lo + cols.stop - cols.start])
        (dx, _), _ = cv2.phaseCorrelate(win[1].astype(np.float64), win[0])
        assert abs(dx) < 1.0, (mode, dx)
