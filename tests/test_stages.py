"""Stage-level checks with known answers: enhancement, fits, and the perspective correction."""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np
import pytest

from ringlocd.frames import Intrinsics
from ringlocd.geometry import RING
from ringlocd.pipeline import edges, mask, motion, numeric, refine
from ringlocd.pipeline.cloud import pixel_rays
from ringlocd.pipeline.cone import fit_cone
from ringlocd.pipeline.detect import Detection, nms
from ringlocd.pipeline.enhance import enhance
from ringlocd.pipeline.fit import fit_concentric, fit_plane, plane_basis, robust_mean
from ringlocd.pipeline.gate import GateLimits
from ringlocd.pipeline.register import pose_matrix, register

INTR = Intrinsics(1280, 800, 880.0, 880.0, 639.5, 399.5)


def test_enhance_removes_illumination_and_keeps_rims() -> None:
    v, u = np.mgrid[0:400, 0:640]
    ramp = (60 + 0.2 * u + 0.1 * v).astype(np.uint8)  # flood fall-off: a slow gradient only
    ring = ramp.copy()
    cv2.circle(ring, (320, 200), 25, 230, thickness=14)
    flat = enhance(ramp)
    lit = enhance(ring)
    assert flat.dtype == np.uint8 and flat.shape == ramp.shape
    inner = (slice(40, -40), slice(40, -40))  # away from the FFT's wrap-around at the border
    assert np.ptp(flat[inner].astype(int)) < 60  # the gradient is gone ...
    assert lit[200, 320 + 25] > 200 and lit[200, 320] < 128  # ... the rim stands out, hole dips
    assert np.all(enhance(np.full((64, 64), 77, np.uint8)) == 128)


def test_plane_fit_is_robust_and_deterministic() -> None:
    rng = np.random.default_rng(0)
    xy = rng.uniform(-10, 10, size=(500, 2))
    n_true = np.array([0.2, -0.1, -1.0]) / np.linalg.norm([0.2, -0.1, -1.0])
    z = 400 - (n_true[0] * xy[:, 0] + n_true[1] * xy[:, 1]) / n_true[2]
    pts = np.column_stack([xy, z + rng.normal(0, 0.2, 500)])
    pts[:40, 2] += 6.0  # wall pixels and mixed edges
    plane = fit_plane(pts)
    assert np.degrees(np.arccos(plane.normal @ n_true)) < 0.5
    assert plane.normal[2] < 0  # toward the camera
    assert abs(plane.signed_distance(np.array([[0.0, 0.0, 400.0]]))[0]) < 0.05
    again = fit_plane(pts)
    assert again.normal.tobytes() == plane.normal.tobytes() and again.d == plane.d


def test_robust_mean_sees_through_one_mm_steps() -> None:
    rng = np.random.default_rng(1)
    values = np.rint(3.3 + rng.normal(0, 0.45, 4000))  # quantised to whole millimetres
    assert robust_mean(values) == pytest.approx(3.3, abs=0.05)
    assert np.median(values) == 3.0  # which the median cannot do


def test_concentric_fit_recovers_centre_and_radii() -> None:
    rng = np.random.default_rng(2)
    a = rng.uniform(0, 2 * np.pi, 150)
    b = rng.uniform(0, np.pi, 80)  # the hole only on one side, as on a tilted ring
    c = np.array([0.3, -0.2])
    rim = c + 12.0 * np.column_stack([np.cos(a), np.sin(a)]) + rng.normal(0, 0.03, (150, 2))
    hole = c + 5.0 * np.column_stack([np.cos(b), np.sin(b)]) + rng.normal(0, 0.03, (80, 2))
    hole[:5] += 2.0  # outliers
    fit = fit_concentric([rim, hole])
    assert np.linalg.norm(fit.centre - c) < 0.01
    assert fit.radii == pytest.approx((12.0, 5.0), abs=0.01)
    with pytest.raises(ValueError, match="edge set 1 has 3 points"):
        fit_concentric([rim, hole[:3]])


def test_back_projection_onto_the_plane_removes_the_ellipse_centre_bias() -> None:
    # A ring's top face tilted 30 degrees, 80 mm off axis at 400 mm.
    tilt = np.radians(30)
    normal = np.array([0.0, np.sin(tilt), -np.cos(tilt)])
    centre = np.array([80.0, 20.0, 400.0])
    e1, e2 = plane_basis(normal)
    a = np.linspace(0, 2 * np.pi, 360, endpoint=False)
    circle = centre + 12.0 * (np.outer(np.cos(a), e1) + np.outer(np.sin(a), e2))
    uv = np.column_stack(
        [
            INTR.fx * circle[:, 0] / circle[:, 2] + INTR.cx,
            INTR.fy * circle[:, 1] / circle[:, 2] + INTR.cy,
        ]
    )
    (ecx, ecy), _, _ = cv2.fitEllipse(uv.astype(np.float32))
    ray = pixel_rays(np.array([ecx]), np.array([ecy]), INTR)[0]
    naive = ray * (normal @ centre) / (normal @ ray)  # the ellipse centre put on the plane
    assert np.linalg.norm(naive - centre) > 0.1  # the bias the issue speaks of (~0.15 mm)
    rays = pixel_rays(uv[:, 0], uv[:, 1], INTR)
    on_plane = rays * ((normal @ centre) / (rays @ normal))[:, None]
    fit = fit_concentric([np.column_stack([(on_plane - centre) @ e1, (on_plane - centre) @ e2])])
    assert np.linalg.norm(fit.centre) < 1e-6 and fit.radii[0] == pytest.approx(12.0, abs=1e-6)


def test_nms_keeps_the_ring_inside_a_halo() -> None:
    ring = Detection((100, 100, 50, 50), 0.80, "original")
    halo = Detection((80, 80, 90, 90), 0.90, "enhanced")  # skin around a black surround
    other = Detection((300, 100, 50, 50), 0.7, "original")
    kept = nms([halo, ring, other, Detection((102, 101, 50, 49), 0.75, "enhanced")])
    assert [d.box for d in kept] == [(100, 100, 50, 50), (300, 100, 50, 50)]


RING_DET = Detection((76, 76, 49, 49), 0.9, "original")


def _ring_beside(
    patch_mask: Callable[[np.ndarray, np.ndarray], np.ndarray], level: int
) -> tuple[np.ndarray, mask.Blob | None]:
    """A ring (outer radius 24 px, hole 10 px) at (100, 100) on skin, with a lit patch of skin
    where ``patch_mask(xx, yy)`` holds; the blurred image and its blob at the middle level."""
    img = np.full((200, 200), 70, np.uint8)
    yy, xx = np.mgrid[0:200, 0:200]
    img[patch_mask(xx, yy)] = level
    rr = np.hypot(xx - 100.0, yy - 100.0)
    img[(rr <= 24) & (rr >= 10)] = 235
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    roi = mask.grow_box(RING_DET.box, img.shape)
    x, y, w, h = roi
    patch = cv2.GaussianBlur(cv2.equalizeHist(img[y : y + h, x : x + w]), (5, 5), 0)
    centre = float(patch[h // 2, w // 2])
    white = float(np.percentile(patch[24:73, 24:73], 90))
    return img, mask._blob_at(patch, roi, RING_DET, centre + 0.5 * (white - centre))


def test_the_blob_is_the_ring_not_the_bright_skin_beside_it() -> None:
    """A lit patch of skin nearly as bright as the ceramic touches the ring: at the middle level
    ring and patch are one blob twice the box; the mask takes the level that parts them."""
    # The patch: a tape edge under the flood, touching the ring.
    img, merged = _ring_beside(lambda xx, yy: (yy >= 60) & (yy < 140) & (xx >= 100), 190)
    det = RING_DET
    assert merged is not None and not mask.plausible(merged, det.box)  # the trap is real
    blob = mask.analyse_blob(img, det)
    assert isinstance(blob, mask.Blob) and blob.hole is not None and mask.plausible(blob, det.box)
    assert abs(max(blob.outer.a, blob.outer.b) - 24.0) < 2.0
    # Only a seed: the edge stage searches +-6 px around it for the sub-pixel rim.
    assert abs(blob.outer.cx - 100.0) < 3.0 and abs(blob.outer.cy - 100.0) < 3.0


def test_a_merged_blob_that_still_fits_the_box_loses_to_a_true_ellipse() -> None:
    """A smaller lit patch merges with the ring at the middle level, and the merged blob still
    fits the detector's box; its bulged outline strays from its ellipse by pixels, so the level
    whose outline is a true ellipse wins."""
    # The patch: a disc touching the rim at 3 o'clock.
    img, merged = _ring_beside(lambda xx, yy: np.hypot(xx - 131.0, yy - 100.0) <= 9, 225)
    det = RING_DET
    assert merged is not None and mask.plausible(merged, det.box)  # the trap: it fits the box
    assert mask.outline_rms_px(merged) > 1.0 + mask.GRID_PX
    blob = mask.analyse_blob(img, det)
    assert isinstance(blob, mask.Blob) and mask.outline_rms_px(blob) < mask.GRID_PX
    assert abs(blob.outer.cx - 100.0) < 0.5 and abs(blob.outer.a - blob.outer.b) < 1.0


def test_a_needle_across_the_annulus_leaves_the_ring_its_hole() -> None:
    """A needle in the hole, its tip on the centre and seen running out over the ceramic, cuts
    the white ring open: its hole runs out into the skin at every level, and the centre shows
    the needle, darker than the skin through the hole. The blob is found again with the skin's
    level read off a wider centre and the cut closed: concentric, and close enough to a ring's
    hole's size to seed the edge search (+-5 px here). A hole too small or off centre is no
    ring's (a sliver between needle and ceramic)."""
    img = np.full((200, 200), 70, np.uint8)
    yy, xx = np.mgrid[0:200, 0:200]
    rr = np.hypot(xx - 100.0, yy - 100.0)
    img[(rr <= 24) & (rr >= 10)] = 235
    # 4 px across (2.5 mm at about 500 mm), from the hole's centre out past the rim at 30 deg.
    along = (xx - 100.0) * np.cos(0.52) + (yy - 100.0) * np.sin(0.52)
    across = -(xx - 100.0) * np.sin(0.52) + (yy - 100.0) * np.cos(0.52)
    img[(np.abs(across) <= 2.0) & (along > -2.0) & (along < 60)] = 30
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    outer = mask.Ellipse(100, 100, 24, 24, 0)

    def blob(hole: mask.Ellipse) -> mask.Blob:
        return mask.Blob(RING_DET.box, outer, hole, np.zeros((5, 1, 2), np.int32))

    assert mask.plausible(blob(mask.Ellipse(101, 99, 10, 9, 0)), RING_DET.box)
    assert not mask.plausible(blob(mask.Ellipse(100, 100, 4, 3, 0)), RING_DET.box)  # too small
    assert not mask.plausible(blob(mask.Ellipse(108, 100, 10, 9, 0)), RING_DET.box)  # off centre
    blob = mask.analyse_blob(img, RING_DET)
    assert (
        isinstance(blob, mask.Blob) and blob.hole is not None and mask.plausible(blob, RING_DET.box)
    )
    assert abs(blob.outer.cx - 100.0) < 1.0 and abs(blob.outer.cy - 100.0) < 1.0
    assert abs(max(blob.outer.a, blob.outer.b) - 24.0) < 2.0
    assert abs(blob.hole.cx - 100.0) < 1.0 and abs(max(blob.hole.a, blob.hole.b) - 10.0) < 2.0


def test_a_clipped_ring_is_refused_with_the_exposure_named() -> None:
    """Ceramic and the skin through its hole both at full scale: nothing parts them, and the
    reason says so (an ops engineer can act on it), as does a box with nothing in it."""
    yy, xx = np.mgrid[0:200, 0:200]
    rr = np.hypot(xx - 100.0, yy - 100.0)
    det = Detection((76, 76, 49, 49), 0.9, "original")
    clipped = np.full((200, 200), 255, np.uint8)
    clipped[(rr > 24) & (rr < 30)] = 60  # a grey surround: the only edge left
    why = mask.analyse_blob(clipped, det)
    assert isinstance(why, str) and "clipped" in why and "exposure too high" in why
    why = mask.analyse_blob(np.full((200, 200), 90, np.uint8), det)  # a flat box: no contrast
    assert isinstance(why, str) and "stands 0 DN out of its centre" in why
    noisy = np.random.default_rng(1).normal(90.0, 4.0, (200, 200)).clip(0, 255).astype(np.uint8)
    why = mask.analyse_blob(noisy, det)  # flat skin and noise: the noise is named
    assert isinstance(why, str) and "pixel noise (4." in why


def test_a_dim_ring_on_textured_skin_stands_out_of_its_noise_whatever_its_box() -> None:
    """A ring 22 DN above the skin through its hole, on textured skin at 541 mm (the
    robustness bench's `texture=1.0` scene that lost it): how many grey levels it stands out
    after equalising depends on what else its box holds (19 with a box 2 px larger, where a
    fixed 20 refused it), but its contrast against the pixel noise, about 7, does not."""
    from ringlocd.bench.robustness import Cell, scene_url
    from ringlocd.clock import VirtualClock
    from ringlocd.drivers import camera_for_url

    url, mode, _ = scene_url(Cell("texture", 1.0), 0)
    with camera_for_url(url, clock=VirtualClock()) as cam:
        gray, depth = cam.acquire(mode)
        intr = cam.intrinsics
    assert depth.truth is not None
    projected = [
        (intr.fx * x / z + intr.cx, intr.fy * y / z + intr.cy)
        for x, y, z in (m.entry_point_mm for m in depth.truth.markers)
    ]
    for box in ((518, 378, 42, 40), (516, 376, 44, 44)):  # the two detectors' boxes on it
        blob = mask.analyse_blob(gray.image, Detection(box, 0.8, "original"))
        assert isinstance(blob, mask.Blob) and blob.hole is not None, blob
        # Its outline's centre is the ring's (the entry point is 3 mm below it: ~2 px here).
        assert min(np.hypot(blob.outer.cx - u, blob.outer.cy - v) for u, v in projected) < 3.0


def _dotted_ring(dots: bool, rim: float = 24.0, hole: float = 10.0) -> np.ndarray:
    """A blurred ring (rim 24 px, hole 10 px unless told) at (100.3, 99.8), 200 DN on 40 DN skin,
    with a dense field of projector dots (one per 16 px^2, about 2 px across, clipped on the
    ceramic)."""
    yy, xx = np.mgrid[0:200, 0:200].astype(np.float64)
    rr = np.hypot(xx - 100.3, yy - 99.8)
    img = cv2.GaussianBlur(np.where((rr <= rim) & (rr >= hole), 200.0, 40.0), (0, 0), 1.2)
    if dots:
        impulses = np.zeros((200, 200))
        rng = np.random.default_rng(3)
        impulses[rng.integers(0, 200, 2500), rng.integers(0, 200, 2500)] = 1.0
        field = cv2.GaussianBlur(impulses, (0, 0), 0.7)
        img = img + 90.0 * field / field.max()
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _edge_radius(img: np.ndarray, r: float, polarity: int, disc: int | None, half: float) -> float:
    """The mean radius of the edge points found around the synthetic ring's circle of ``r``,
    the dots taken off with a ``disc`` px opening (None: not at all)."""
    patch = edges.prepare(img, (40, 40, 120, 120), disc)
    pts, _, _ = edges.edge_points(
        patch, (40, 40), mask.Ellipse(100.3, 99.8, r, r, 0), polarity, half
    )
    return float(np.mean(np.hypot(pts[:, 0] - 100.3, pts[:, 1] - 99.8)))


def test_despeckle_takes_the_dots_off_and_leaves_the_edges() -> None:
    """Oneshot's gray image carries the projector's dots; despeckling removes them from skin
    and ceramic alike and leaves the ring's edges where the undotted image has them."""
    yy, xx = np.mgrid[0:200, 0:200]
    rr = np.hypot(xx - 100.3, yy - 99.8)
    clean, dotted = _dotted_ring(False), _dotted_ring(True)
    lift = dotted.astype(float) - clean
    assert lift[(rr > 30) & (rr < 60)].mean() > 8.0  # the trap is real: dots brighten the skin
    disc = mask.despeckle_disc_px(24.0 - 10.0)  # the annulus: as wide as it, up to the most
    assert disc == mask.DESPECKLE_MAX_PX
    left = mask.despeckle(dotted, disc).astype(float) - clean
    # Skin and ceramic keep under a quarter of the dots' lift. The hole keeps more: it is only a
    # few discs across, and specks that touch its slope come partly back (mask.py).
    for band, share in (
        ((rr > 30) & (rr < 60), 0.25),
        ((rr > 13) & (rr < 21), 0.25),
        (rr < 6, 0.7),
    ):
        assert abs(left[band].mean()) < share * lift[band].mean()
    for r, polarity, most in ((24, -1, 0.15), (10, +1, 0.25)):
        moved = _edge_radius(dotted, r, polarity, disc, 4) - _edge_radius(
            clean, r, polarity, None, 4
        )
        assert abs(moved) < most


def test_despeckle_takes_a_lone_speck_off_flat_skin_entirely() -> None:
    """The reconstruction steps give back only what touches something that survived the
    erosion: a lone projector dot narrower than the disc comes off flat skin to the last level."""
    dot = np.zeros((60, 60))
    dot[30, 30] = 1.0
    blurred = cv2.GaussianBlur(dot, (0, 0), 0.6)
    image = np.clip(np.rint(40.0 + 150.0 * blurred / blurred.max()), 0, 255).astype(np.uint8)
    assert image.max() == 190  # the speck is there
    assert np.array_equal(
        mask.despeckle(image, mask.DESPECKLE_MIN_PX), np.full((60, 60), 40, np.uint8)
    )


def test_the_mask_stage_runs_again_with_the_disc_its_first_blob_allows() -> None:
    """The mask stage starts with the smallest disc (a box cannot tell the annulus's width) and
    runs again with the one the blob it found allows: 9 px on a wide annulus, 7 px on a narrow
    one, and keeps that blob, hole and all."""
    used: list[int] = []
    plain = mask.despeckle

    def spy(window: np.ndarray, disc_px: int) -> np.ndarray:
        used.append(disc_px)
        return plain(window, disc_px)

    cases = (((24.0, 10.0), (76, 76, 49, 49), [5, 9]), ((12.0, 5.0), (88, 88, 25, 25), [5, 7]))
    try:
        mask.despeckle = spy
        for (rim, hole), box, discs in cases:
            used.clear()
            blob = mask.analyse_blob(
                _dotted_ring(True, rim, hole), Detection(box, 0.9, "original"), speckle=True
            )
            assert isinstance(blob, mask.Blob) and blob.hole is not None
            assert used == discs
            assert abs(blob.outer.cx - 100.3) < 0.5 and abs(blob.outer.cy - 99.8) < 0.5
    finally:
        mask.despeckle = plain


def test_the_dots_opening_is_as_wide_as_the_annulus_within_its_bounds() -> None:
    """The edge stage's disc follows the blob's narrowest annulus width, odd and within 5-9 px,
    and the smallest where the width is no number."""
    widths = (-3.0, 4.9, 7.0, 8.99, 9.0, 13.0, float("nan"))
    assert [mask.despeckle_disc_px(w) for w in widths] == [5, 5, 7, 7, 9, 9, 5]
    outline, hole = mask.Ellipse(50, 50, 20, 14, 30), mask.Ellipse(50, 50, 8, 6, 30)
    contour = np.zeros((5, 1, 2), np.int32)
    assert mask.Blob((0, 0, 100, 100), outline, hole, contour).annulus_px == 8.0
    assert mask.Blob((0, 0, 100, 100), outline, None, contour).annulus_px == 0.0


def test_despeckle_gives_back_what_the_opening_trims_off_a_narrow_annulus() -> None:
    """A ring far off and steeply tilted shows an annulus about as narrow as the opening's disc
    (7 px: 600 mm, 45 degrees), which the opening alone trims, darkening the ceramic and moving
    both edges into it; the reconstruction steps give part of that back."""
    yy, xx = np.mgrid[0:200, 0:200]
    rr = np.hypot(xx - 100.3, yy - 99.8)
    clean, dotted = _dotted_ring(False, 12.0, 5.0), _dotted_ring(True, 12.0, 5.0)
    px = mask.despeckle_disc_px(12.0 - 5.0)  # no wider than the annulus
    assert px == 7
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (px, px))
    ceramic = (rr > 7) & (rr < 10)
    opened = cv2.morphologyEx(dotted, cv2.MORPH_OPEN, disc).astype(float) - clean
    kept = mask.despeckle(dotted, px).astype(float) - clean
    assert opened[ceramic].mean() < -10.0  # the trap is real
    assert kept[ceramic].mean() > opened[ceramic].mean() + 3.0

    def moved(img: np.ndarray) -> float:
        rim = _edge_radius(img, 12, -1, px, 3) - _edge_radius(clean, 12, -1, None, 3)
        hole = _edge_radius(img, 5, +1, px, 3) - _edge_radius(clean, 5, +1, None, 3)
        return rim - hole

    plain = edges.despeckle
    try:
        edges.despeckle = lambda w, _px: cv2.morphologyEx(np.asarray(w), cv2.MORPH_OPEN, disc)
        trimmed = moved(dotted)
    finally:
        edges.despeckle = plain
    assert moved(dotted) < trimmed - 0.05 and trimmed > 0.3


def _ring_rays(
    centre: np.ndarray, normal: np.ndarray, fx: float, noise_px: float, seed: int
) -> list[np.ndarray]:
    """The camera rays (z = 1) of a ring's rim and hole (12 and 5 mm) on the plane through
    ``centre`` with ``normal``, seen with ``noise_px`` of edge noise at focal length ``fx``."""
    rng = np.random.default_rng(seed)
    e1, e2 = plane_basis(normal)
    phi = np.linspace(0.0, 2 * np.pi, 160, endpoint=False)
    out = []
    for radius in (12.0, 5.0):
        pts = centre + radius * (np.outer(np.cos(phi), e1) + np.outer(np.sin(phi), e2))
        rays = pts / pts[:, 2:3]
        out.append(rays + np.column_stack([rng.normal(0, noise_px / fx, (len(phi), 2)), 0 * phi]))
    return out


def _turned(normal: np.ndarray, deg: float) -> np.ndarray:
    e1, _ = plane_basis(normal)
    n = np.cos(np.radians(deg)) * normal + np.sin(np.radians(deg)) * e1
    return np.asarray(n / np.linalg.norm(n))


def _cone_at(tilt_deg: float, off_deg: float, prior_deg: float, noise_px: float, seed: int):  # type: ignore[no-untyped-def]
    """A ring at ``tilt_deg`` whose depth plane is ``off_deg`` off, with a prior sd of
    ``prior_deg``: the truth's centre and normal, the depth's normal, and the cone's fit."""
    centre = np.array([20.0, -10.0, 450.0])
    normal = _turned(-centre / np.linalg.norm(centre), tilt_deg)
    depth_normal = _turned(normal, off_deg)
    prior = np.radians(prior_deg) ** 2 * np.eye(2)
    rays = _ring_rays(centre, normal, 800.0, noise_px, seed)
    cone = fit_cone(
        rays, [np.zeros(160)] * 2, centre, depth_normal, prior, plane_basis(depth_normal)
    )
    return centre, normal, depth_normal, cone


def _deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))


def test_the_outline_corrects_a_tilted_depth_plane() -> None:
    """A ring at 40 deg whose depth plane is 3 deg off: the circles' fit on the cone of its
    edge rays finds the true tilt, and the top centre the tilt error had moved."""
    centre, normal, _, cone = _cone_at(40.0, 3.0, 3.0, 0.1, 1)
    assert cone is not None
    assert _deg(cone.normal, normal) < 0.5  # from 3 deg
    # The entry point lies 3 mm below the top: the tilt error had moved it 0.16 mm sideways.
    entry_err = (cone.centre - 3 * cone.normal) - (centre - 3 * normal)
    assert np.linalg.norm(entry_err) < 0.05


def test_a_firm_prior_holds_the_tilt_and_a_contradicted_one_is_refused() -> None:
    """The depth's tilt weighs by its stated precision: a prior fifty times firmer than its
    error keeps the fit near it. A depth plane 3 sigma off is corrected; one 5 sigma off
    contradicts the outline beyond chance, and no fit comes back, so the depth's plane and
    the covariance that describes it stand."""
    _, normal, depth_normal, cone = _cone_at(40.0, 1.0, 0.02, 0.3, 3)
    assert cone is not None and _deg(cone.normal, depth_normal) < _deg(cone.normal, normal)
    _, normal, _, cone = _cone_at(40.0, 3.0, 1.0, 0.1, 4)
    assert cone is not None and _deg(cone.normal, normal) < 0.5
    assert _cone_at(40.0, 5.0, 1.0, 0.1, 4)[3] is None


def test_the_prior_counts_in_whatever_basis_it_is_stated() -> None:
    """The depth's plane fit states its tilt covariance about its own basis, which plane_basis
    may turn by 90 deg from the cone's (it switches its reference axis): the same prior in
    either basis gives the same fit."""
    centre = np.array([20.0, -10.0, 450.0])
    normal = _turned(-centre / np.linalg.norm(centre), 35.0)
    depth_normal = _turned(normal, 2.0)
    rays = _ring_rays(centre, normal, 800.0, 0.2, 5)
    e1, e2 = plane_basis(depth_normal)
    cov = np.radians(np.array([[2.0, 0.0], [0.0, 0.5]])) ** 2  # firm across, loose along e1
    a = fit_cone(rays, [np.zeros(160)] * 2, centre, depth_normal, cov, (e1, e2))
    turned = fit_cone(rays, [np.zeros(160)] * 2, centre, depth_normal, cov[::-1, ::-1], (e2, -e1))
    assert a is not None and turned is not None
    assert _deg(a.normal, turned.normal) < 1e-3


def test_a_straight_on_outline_leaves_the_tilt_to_the_depth() -> None:
    """Seen straight on, a small tilt hardly changes the outline (its flattening grows with the
    tilt's square), so the depth's tilt, as the prior, decides: the fit does not chase noise."""
    centre = np.array([0.0, 0.0, 400.0])
    normal = -centre / np.linalg.norm(centre)
    prior = np.radians(1.0) ** 2 * np.eye(2)
    rays = _ring_rays(centre, normal, 800.0, 0.3, 2)
    cone = fit_cone(rays, [np.zeros(160)] * 2, centre, normal, prior, plane_basis(normal))
    assert cone is not None
    assert _deg(cone.normal, normal) < 1.0
    assert np.linalg.norm(cone.centre - centre) < 0.05


def test_the_top_face_window_does_not_truncate_noisy_depth() -> None:
    """400P depth on a ring's top face has a noise sigma near 1 mm. Kept only within 1.5 mm
    of the first plane, the points' residuals understated that noise (so did the plane's
    stated tilt) and the refit stayed near the first plane's error; the window follows the
    band's own spread instead."""
    rng = np.random.default_rng(7)
    r = rng.uniform(6.2, 10.8, 4000)
    phi = rng.uniform(0, 2 * np.pi, 4000)
    noise = 1.2
    pts = np.column_stack([r * np.cos(phi), r * np.sin(phi), 466.0 + rng.normal(0, noise, 4000)])
    tilted = _turned(np.array([0.0, 0.0, -1.0]), 3.0)
    first = refine.Plane(tilted, -float(tilted @ [0.0, 0.0, 466.0]), 0.0, 0)
    plane, _, top = refine._reselect(pts, first, np.array([0.0, 0.0, 466.0]), GateLimits())
    assert top.mean() > 0.95  # the first plane's tilt and the noise keep almost every point
    assert abs(plane.rms_mm - noise) < 0.1 * noise
    assert _deg(plane.normal, np.array([0.0, 0.0, -1.0])) < 0.3


def _noisy_ring_cloud(
    sigma_mm: float, tilt_deg: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """A ring on flat skin seen from 450 mm (a 0.9 mm grid out to 16 mm from its axis), its depth
    noisy along each pixel's ray with ``sigma_mm``; and its true ring-to-camera pose."""
    g = np.arange(-16.0, 16.0, 0.9)
    x, y = (a.ravel() for a in np.meshgrid(g, g))
    r = np.hypot(x, y)
    on_ring = (r >= RING.hole_radius_mm) & (r <= RING.outer_radius_mm)
    local = np.column_stack([x, y, np.where(on_ring, RING.height_mm, 0.0)])[r < 16.0]
    t = np.radians(tilt_deg)
    turn = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(t), -np.sin(t)], [0.0, np.sin(t), np.cos(t)]])
    axes = turn @ np.diag([1.0, -1.0, -1.0])  # the ring's z toward the camera
    pts = local @ axes.T + np.array([0.0, 0.0, 450.0])
    rays = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    pts = pts + rays * rng.normal(0.0, sigma_mm, len(pts))[:, None]
    return pts, pose_matrix(np.array([0.0, 0.0, 450.0]), axes[:, 2], axes[:, 0])


@pytest.mark.parametrize("tilt_deg", [0.0, 35.0])
def test_icp_height_does_not_drift_toward_the_camera_in_noisy_depth(tilt_deg: float) -> None:
    # Without the walls continued above the top face (register.py), this 1.5 mm noise pulled the
    # height 0.21 mm (0.15 mm at 35 deg) toward the camera on these rings, and at least 0.107 mm
    # for other seeds (checked); now the mean is -0.04 to -0.11 mm, a residue the other way
    # (standard error 0.02 mm), so the check is one-sided with a loose floor.
    rng = np.random.default_rng(7)
    heights = []
    for _ in range(24):
        pts, truth = _noisy_ring_cloud(1.5, tilt_deg, rng)
        pose = register(pts, truth).pose
        top = pose[:3, 3] + RING.height_mm * pose[:3, 2]
        heights.append(float(truth[:3, 2] @ (top - truth[:3, 3])) - RING.height_mm)
    assert -0.2 < np.mean(heights) < 0.05, heights


def _same_bits(got: object, want: object) -> bool:
    return bool(np.asarray(got).dtype == np.asarray(want).dtype) and (
        np.asarray(got).tobytes() == np.asarray(want).tobytes()
    )


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("n", [1, 2, 7, 8, 191, 192])
def test_the_pipelines_median_and_norms_give_numpys_bits(dtype: type, n: int) -> None:
    rng = np.random.default_rng(n)
    a = (rng.normal(size=n) * 10.0 ** rng.integers(-3, 4, size=n)).astype(dtype)
    a[: n // 3] = a[0]  # ties, as rounded depth makes them
    assert _same_bits(numeric.median(a), np.median(a))
    assert _same_bits(numeric.median(a.reshape(1, -1)), np.median(a))  # over all of it
    zeros = np.full(n, -0.0, dtype)  # numpy's mean sums from +0.0: a middle of -0.0 gives +0.0
    zeros[: n // 2] = 1.0
    assert _same_bits(numeric.median(zeros), np.median(zeros))
    with_nan = a.copy()
    with_nan[n // 2] = -np.nan  # numpy gives the array's own NaN back, sign and all
    with np.errstate(invalid="ignore"):
        assert _same_bits(numeric.median(with_nan), np.median(with_nan))
    pts = rng.normal(size=(n, 3, 2)).astype(dtype)
    for axis in (0, 1, 2):
        for keep in (False, True):
            want = np.linalg.norm(pts, axis=axis, keepdims=keep)
            assert _same_bits(numeric.norms(pts, axis=axis, keepdims=keep), want)


def test_the_pipelines_median_leaves_other_input_to_numpy() -> None:
    halves = np.array([60000.0, 60000.0], np.float16)  # numpy's mean sums float16 in float32
    for a in (np.arange(5, dtype=np.uint8), halves, np.array(3.5)):
        assert _same_bits(numeric.median(a), np.median(a))
    with pytest.warns(RuntimeWarning):
        assert np.isnan(numeric.median(np.zeros(0)))


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_the_motion_steps_condition_number_is_numpys(dtype: type) -> None:
    rng = np.random.default_rng(3)
    for _ in range(200):
        g = rng.normal(size=(50, 2)) * [1.0, 10.0 ** rng.uniform(-3.5, 0)]  # up to about 1e7
        h = (g.T @ g).astype(dtype)  # the step's sums are float32, as the images are
        want = np.linalg.cond(h.astype(np.float64))
        assert motion._condition(h) == pytest.approx(want, rel=1e-6)
    assert motion._condition(np.zeros((2, 2))) == np.inf
    assert motion._condition(np.array([[1.0, 1.0], [1.0, 1.0]])) == np.inf
    assert motion._condition(np.array([[np.nan, 0.0], [0.0, 1.0]])) == np.inf
    assert motion._condition(np.array([[np.inf, 0.0], [0.0, 1.0]])) == np.inf
