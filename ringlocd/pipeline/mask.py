"""Stage 3, mask: BLOB analysis per ROI, a contour mask the size of the depth map, masked depth.

Section 2.2.4 of the paper: the ROI is segmented (equalise, Gaussian, binarise), the blob's contour
is drawn into an empty array the size of the depth map, and the mask multiplies the depth. The
multiplication is done in floating point, never through uint8 (which would destroy the depth), and
the zeros (outside the mask, or invalid depth) are dropped.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ringlocd.geometry import RING
from ringlocd.pipeline.fit import mad_scale
from ringlocd.pipeline.numeric import norms
from ringlocd.pipeline.types import Box, Detection

ROI_GROW = 0.45  # each side of the detector's box grows by this fraction, to include the skin
MASK_GROW = 0.35  # the mask reaches this fraction of the outer radius beyond the ring's contour


@dataclass(frozen=True)
class Ellipse:
    """An image ellipse: centre (px), semi-axes a (along ``angle_deg``) and b, as cv2 fits them."""

    cx: float
    cy: float
    a: float
    b: float
    angle_deg: float

    @classmethod
    def from_contour(cls, contour: np.ndarray, offset: tuple[int, int] = (0, 0)) -> Ellipse:
        (cx, cy), (w, h), ang = cv2.fitEllipse(contour)
        return cls(cx + offset[0], cy + offset[1], w / 2.0, h / 2.0, ang)

    def level(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """sqrt of the implicit form: < 1 inside, 1 on the ellipse, > 1 outside."""
        t = np.deg2rad(self.angle_deg)
        du, dv = u - self.cx, v - self.cy
        x = du * np.cos(t) + dv * np.sin(t)
        y = -du * np.sin(t) + dv * np.cos(t)
        return np.sqrt((x / self.a) ** 2 + (y / self.b) ** 2)

    def points(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """``n`` points on the ellipse and their unit outward normals, both (n, 2)."""
        s = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
        t = np.deg2rad(self.angle_deg)
        rot = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
        local = np.column_stack([self.a * np.cos(s), self.b * np.sin(s)])
        normal = np.column_stack([self.b * np.cos(s), self.a * np.sin(s)])
        normal /= norms(normal, axis=1, keepdims=True)
        return local @ rot.T + [self.cx, self.cy], normal @ rot.T


@dataclass(frozen=True)
class Blob:
    """The BLOB analysis of one ROI: the ring's outer contour and its hole, in image pixels."""

    roi: Box
    outer: Ellipse
    hole: Ellipse | None
    contour: np.ndarray  # (n, 1, 2) int32, full-image coordinates

    @property
    def annulus_px(self) -> float:
        """The bright annulus's narrowest width (px), lit walls included: the outline's minor
        semi-axis less the hole's (0 without a hole)."""
        if self.hole is None:
            return 0.0
        return min(self.outer.a, self.outer.b) - min(self.hole.a, self.hole.b)


def grow_box(box: Box, shape: tuple[int, int], grow: float = ROI_GROW) -> Box:
    """``box`` grown by ``grow`` of its size on each side, clipped to the image."""
    x, y, w, h = box
    dx, dy = round(w * grow), round(h * grow)
    x0, y0 = max(0, x - dx), max(0, y - dy)
    x1, y1 = min(shape[1], x + w + dx), min(shape[0], y + h + dy)
    return (x0, y0, x1 - x0, y1 - y0)


# The projector's dots in a oneshot gray image are bright specks 1-3 px across that add to the
# flood-lit scene. A grey opening (erode, then dilate) with a disc wider than a dot takes them off,
# but it also trims every bright region about as narrow as the disc: the ring's annulus is 7 of
# its 24 mm, 15 px wide at 400 mm straight on but 7 px at 600 mm and 45 degrees, where the
# opening alone moved the rim out and the hole in across the tilt (+0.10 / -0.07 mm there without
# dots or noise). So the opening is followed by a few steps of geodesic reconstruction under the
# image (a truncated opening by reconstruction): 3x3 dilations, never above the image, give back
# the shoulders the opening trimmed within one disc's width of what it kept, while a lone speck
# on flat skin stays off, as nothing brighter that survived the erosion reaches it. Specks that
# touch a brighter region come partly back, as high as where they touch it: dense dots touching
# each other, and most of the dots in a hole only a few discs across (on the synthetic dotted
# ring of tests/test_stages.py the skin keeps 0.20 of the dots' lift, against 0.10 after the
# opening alone, and the hole 0.57 against 0.10). Measured against the opening alone (5 px), 24
# scenes x 2 frames each, poses with the r95 gate lifted (published: r95 <= 0.5 mm; inside: also
# within it): `oneshot` (300-600 mm, 0-45 deg) error across the ray rms 0.168 -> 0.142 mm, 121 ->
# 121 inside; `mixed` 0.276 -> 0.233 mm, 51 -> 56 inside. A full reconstruction (until nothing
# changes) costs 20 times as much. A disc of 3 px left dots behind (oneshot error p95 0.35 -> 0.39
# mm). A median filter, used before, took the middle of dot and flood light where the dots are
# dense, so it lifted the dark side of an edge more than the bright side and moved the edge
# (oneshot poses 0.09 mm too near the camera on the simulator, 22 % of them outside their r95).
#
# The disc's width. The optics blur the dots into one another, and a disc little wider than a dot
# still finds their overlaps brighter than the flood between them, so the opened image keeps a
# texture at the dots' pitch that moves every edge point a little; a wider disc reaches the floor
# between the dots more often. For the edge stage, where that texture moves the pose, the disc is
# as wide as the ring's bright annulus at its narrowest (the blob's: top face and lit walls), so
# the opening cannot take the ring off there, and at most DESPECKLE_MAX_PX, the best of 5-11 px on
# three dot patterns (docs/robustness-history.md, the dots' step). The mask stage has
# only the detector's box at first, which cannot tell the annulus's narrowest width (an
# axis-aligned box round a turned ellipse is wider than its minor axis), so it starts with the
# smallest disc, wider than the simulator's nominal dots (about 2 px), and runs again with the
# disc the blob it found allows.
DESPECKLE_MIN_PX = 5
DESPECKLE_MAX_PX = 9


def despeckle_disc_px(annulus_px: float) -> int:
    """The opening's disc (odd, px) for a ring whose bright annulus is ``annulus_px`` wide at its
    narrowest: as wide as that, within DESPECKLE_MIN_PX..DESPECKLE_MAX_PX (see above); the
    smallest where the width is not a finite number."""
    if not np.isfinite(annulus_px):
        return DESPECKLE_MIN_PX
    k = int(np.floor(annulus_px))
    k -= 1 - k % 2  # the odd width at or below it
    return max(DESPECKLE_MIN_PX, min(DESPECKLE_MAX_PX, k))


def despeckle(window: np.ndarray, disc_px: int) -> np.ndarray:
    """``window`` without the projector's dots: a grey opening with a ``disc_px`` disc, then as
    many 3x3 steps of reconstruction under the window (see above; ``despeckle_disc_px``)."""
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (disc_px, disc_px))
    image = np.asarray(window)
    out = np.asarray(cv2.morphologyEx(image, cv2.MORPH_OPEN, disc))
    step = np.ones((3, 3), np.uint8)
    for _ in range(disc_px):  # one disc's width of steps
        out = np.minimum(cv2.dilate(out, step), image)
    return out


def touches_border(box: Box, shape: tuple[int, int], margin: int = 2) -> bool:
    """True if ``box`` comes within ``margin`` px of the image edge."""
    x, y, w, h = box
    return x <= margin or y <= margin or x + w >= shape[1] - margin or y + h >= shape[0] - margin


# Binarisation levels, as fractions of the way from what the ROI's centre shows to the ring's
# white, tried in turn until one gives a plausible contour with a hole. Blur, a hot spot, a dim
# exposure or a steep tilt move the best level; no single one holds for every image. The high
# ones part a ring from skin almost as bright (a lit tape edge, a hot spot on textured skin).
LEVELS = (0.5, 0.35, 0.65, 0.25, 0.75, 0.85)
# The detector's box is the ring's outer outline (its training labels are the projected rims), so
# the blob's major semi-axis is about half the box's longer side (0.85-1.0 of it measured on our
# takes). Outside this band the blob took in skin as bright as the ring, or lost part of the
# ring. The hole's outline is 10/24 of the ring's; a tilted wall hides part of it across the
# tilt, but not along its major axis, and moves the hole seen and the outline seen alike (each
# by half the wall's shift), so the two stay concentric. A hole much smaller than that, or off
# centre, is a gap in the ceramic's blob (where an occluder cut it, below), not the ring's hole.
OUTER_TO_BOX = (0.7, 1.25)
GRID_PX = 0.5  # a traced contour's pixel steps: outlines closer than this fit equally well
HOLE_TO_OUTER = (0.25, 0.7)  # a ring's 5/12, with room for the mask's levels and the blur
# Of the outline's major semi-axis. Only perspective and the pixel grid part the two centres
# (the wall moves both alike); an eighth of the rim's radius is what one wall's shift would be
# at 45 degrees, and twice that is clear of anything a ring shows.
HOLE_OFFSET_MAX = 0.25
# A thin occluder across the annulus (a needle in the hole, an ECG lead) cuts the white ring open,
# and its hole then runs out into the skin: no level finds it. Where none does, the levels are
# tried again with each binary image closed by a disc of this fraction of the hole's radius that
# the box implies (RING's 5/12 of its half side): a closing bridges a gap narrower than its disc and
# leaves a convex outline, and a hole whose curvature radius is wider than it, as they were (at
# 45 degrees the hole's sharpest curvature radius is half its radius). A 2.5 mm needle is a
# quarter of the hole's 10 mm, so the disc, 0.8 of the hole's radius across, bridges it with room
# for the blur. It fills the hole seen once that is under 0.8 of its radius across the tilt
# (the wall hides 3 tan(theta) mm of it), beyond about 50 degrees (the bench draws up to 45).
CLOSING_OF_HOLE = 0.4
RING_HOLE_TO_OUTER = RING.hole_radius_mm / RING.outer_radius_mm


def plausible(blob: Blob, box: Box) -> bool:
    """The blob's outline fits the detector's box, and its hole is the ring's: concentric with
    it and of a ring's hole's size."""
    if blob.hole is None:
        return False
    outer = max(blob.outer.a, blob.outer.b)
    half_box = max(box[2], box[3]) / 2.0
    hole = max(blob.hole.a, blob.hole.b)
    offset = float(np.hypot(blob.hole.cx - blob.outer.cx, blob.hole.cy - blob.outer.cy))
    return bool(
        OUTER_TO_BOX[0] * half_box <= outer <= OUTER_TO_BOX[1] * half_box
        and HOLE_TO_OUTER[0] * outer <= hole <= HOLE_TO_OUTER[1] * outer
        and offset <= HOLE_OFFSET_MAX * outer
    )


def outline_rms_px(blob: Blob) -> float:
    """How far (rms, px) the blob's outer contour strays from the ellipse fitted to it.

    A ring's outline is an ellipse to within the pixel grid; a blob that took in a patch of skin
    as bright as the ceramic has a bulge, and so strays by pixels. To first order in the
    distance, (level - 1) times the mean semi-axis is the distance along the ray from the centre.
    """
    pts = blob.contour.reshape(-1, 2).astype(np.float64)
    e = blob.outer
    off = (e.level(pts[:, 0], pts[:, 1]) - 1.0) * np.sqrt(e.a * e.b)
    return float(np.sqrt(np.mean(off * off)))


def analyse_blob(gray: np.ndarray, det: Detection, speckle: bool = False) -> Blob | str:
    """Equalise, blur and binarise the ROI; return the blob nearest its centre, or why there is
    none (the rejection's reason).

    Of the levels whose blob is ``plausible``, the earliest whose outline is within GRID_PX of
    the truest ellipse among them wins (``outline_rms_px``); failing that, the first with a
    hole (the later stages then say what is wrong with it), or the first blob at all. Taking
    the first plausible level instead took, on dim or hot-spotted skin, a blob merged with the
    skin that still fitted the box, and the edge search then missed the hole.

    ``speckle``: the gray image carries the projector's dots (oneshot), which ``despeckle``
    removes first with the smallest disc; where the blob found shows an annulus wide enough for
    a wider one (``despeckle_disc_px``, as the edge stage uses), the analysis is run again on
    the window despeckled with it, and its blob is kept if it has a hole.
    """
    roi = grow_box(det.box, gray.shape)
    x, y, w, h = roi
    if w < 8 or h < 8:
        return f"blob analysis found no ring contour: the ROI is {w}x{h} px"
    window = gray[y : y + h, x : x + w]
    if not speckle:
        return _blob_in(window, roi, det, gray)
    found = _blob_in(despeckle(window, DESPECKLE_MIN_PX), roi, det, gray)
    disc = despeckle_disc_px(found.annulus_px) if isinstance(found, Blob) else DESPECKLE_MIN_PX
    if disc == DESPECKLE_MIN_PX:
        return found
    again = _blob_in(despeckle(window, disc), roi, det, gray)
    return again if isinstance(again, Blob) and again.hole is not None else found


def _blob_in(window: np.ndarray, roi: Box, det: Detection, gray: np.ndarray) -> Blob | str:
    """``analyse_blob`` on the ROI's ``window`` (its dots already off, where it had any)."""
    x, y = roi[0], roi[1]
    patch = cv2.GaussianBlur(cv2.equalizeHist(window), (5, 5), 0)
    # Binarise between the white ring and what its centre shows (the skin through the hole, or
    # an electrode's snap): a global Otsu split would often fall between the black surround and
    # the skin instead, merging ring and skin into one blob without a hole.
    bx, by, bw, bh = det.box
    box = (slice(by - y, by - y + bh), slice(bx - x, bx - x + bw))
    cu, cv_ = round(det.centre[0]) - x, round(det.centre[1]) - y
    centre = _centre_of(cu, cv_, max(1, min(bw, bh) // 12))
    centre_level = float(np.median(patch[centre]))
    white = float(np.percentile(patch[box], 90))
    contrast = float(np.percentile(window[box], 90)) - float(np.median(window[centre]))
    noise = pixel_noise(window)
    if contrast < max(CONTRAST_SIGMAS * noise, 1.0):
        return _no_contrast(gray, det.box, contrast, noise)
    found = _best_level(patch, roi, det, _levels(centre_level, white), 0)
    if isinstance(found, Blob) and plausible(found, det.box):
        return found
    # An occluder (above): what the centre shows is then the needle's tip, darker than the skin
    # through the hole, and a level half-way from it to the ceramic counts that skin as white.
    # So the skin's level is read where most of a wider centre shows it (its upper quartile:
    # the needle covers under half of it), and the cut the occluder leaves is closed.
    # A tenth of the box each side of the centre: inside the hole seen up to about 50 degrees.
    skin = float(np.percentile(patch[_centre_of(cu, cv_, max(1, min(bw, bh) // 10))], 75))
    closing = max(1, round(CLOSING_OF_HOLE * max(bw, bh) / 2.0 * RING_HOLE_TO_OUTER))
    closed = _best_level(patch, roi, det, _levels(skin, white), closing)
    return closed if isinstance(closed, Blob) and plausible(closed, det.box) else found


def _centre_of(cu: int, cv: int, r: int) -> tuple[slice, slice]:
    """The square of half-width ``r`` (px) about (cu, cv), as the window's slices."""
    return (slice(cv - r, cv + r + 1), slice(cu - r, cu + r + 1))


def _levels(centre_level: float, white: float) -> list[float]:
    """The binarisation levels (LEVELS) between what the centre shows and the ring's white."""
    return [centre_level + frac * (white - centre_level) for frac in LEVELS]


def _best_level(
    patch: np.ndarray, roi: Box, det: Detection, levels: list[float], closing_px: int
) -> Blob | str:
    """The blob at the first of ``levels`` whose outline is within GRID_PX of the truest
    plausible one; failing any plausible blob, the first with a hole, or the first at all (the
    binary images closed by a ``closing_px`` disc first, where it is not 0)."""
    candidates: list[tuple[Blob, float]] = []
    with_hole: Blob | None = None
    first: Blob | None = None
    for level in levels:
        blob = _blob_at(patch, roi, det, level, closing_px)
        if blob is not None and plausible(blob, det.box):
            candidates.append((blob, outline_rms_px(blob)))
            if candidates[0][1] <= GRID_PX:  # no later outline can beat it by more than that
                return candidates[0][0]
        if blob is not None and blob.hole is not None:
            with_hole = with_hole or blob
        first = first or blob
    if candidates:
        # Outlines within the pixel grid's half pixel of the truest are equally good; of those
        # the earliest level wins (the middle one first: it cuts a blurred step nearest its
        # edge, while the lower ones grow the outline into the blur and shrink the hole).
        best = min(f for _, f in candidates)
        return next(b for b, f in candidates if f <= best + GRID_PX)
    return with_hole or first or "blob analysis found no ring contour at any level"


CLIPPED_DN = 254  # 8-bit values at or above this are taken as clipped
# The ring must stand out of its centre (the box's brightest tenth against the centre's median,
# in DN) by more than the window's pixel noise before any level can part them. A fixed 20 grey
# levels of the equalised window had refused a ring on textured skin at 541 mm that stood 22 DN
# out over noise of about 3 DN (19 levels: how many the equalising gives depends on what else
# the box holds, so a 2 px larger box lost it). Clipped, dark or flat windows stand about 0 out.
CONTRAST_SIGMAS = 3.0


def pixel_noise(window: np.ndarray) -> float:
    """The window's pixel noise (DN): the robust sigma of neighbour differences along rows over
    the square root of 2. Edges and texture are few of the pairs, so the median ignores them."""
    d = np.diff(window.astype(np.float64), axis=1)
    return mad_scale(d.ravel()) / np.sqrt(2.0) if d.size else 0.0


def _no_contrast(gray: np.ndarray, box: Box, contrast: float, noise: float) -> str:
    """Why the ring does not stand out of its centre by ``contrast`` DN against the window's
    ``noise``: clipped (the ceramic and the skin seen through the hole both at full scale, so no
    level parts them), or no contrast at all (too little light, or nothing but flat skin)."""
    x, y, w, h = box
    inner = gray[y : y + h, x : x + w]
    clipped = float(np.mean(inner >= CLIPPED_DN))
    if clipped >= 0.25:  # the annulus alone covers 65 % of its box; a quarter is no highlight
        return (
            f"blob analysis found no ring contour: {clipped:.0%} of the box is clipped at "
            f"{CLIPPED_DN}+ DN (exposure too high for this ring)"
        )
    return (
        f"blob analysis found no ring contour: the ring stands {contrast:.0f} DN out of its "
        f"centre, under {CONTRAST_SIGMAS:.0f} x the pixel noise ({noise:.1f} DN)"
    )


def _blob_at(
    patch: np.ndarray, roi: Box, det: Detection, level: float, closing_px: int = 0
) -> Blob | None:
    """The blob nearest the detection's centre in ``patch`` binarised at ``level`` (and closed
    by a disc of radius ``closing_px``, where it is not 0)."""
    x, y = roi[0], roi[1]
    _, binary = cv2.threshold(patch, level, 255, cv2.THRESH_BINARY)
    if closing_px > 0:
        disc = cv2.getStructuringElement(
            cv2.MORPH_ELLIPSE, (2 * closing_px + 1, 2 * closing_px + 1)
        )
        binary = cv2.morphologyEx(binary, cv2.MORPH_CLOSE, disc)
    contours, hierarchy = cv2.findContours(binary, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    if hierarchy is None:
        return None
    centre = np.array(det.centre) - (x, y)
    best, best_key = -1, None
    for i, c in enumerate(contours):
        if hierarchy[0][i][3] != -1 or len(c) < 5:  # outer contours only
            continue
        area = cv2.contourArea(c)
        dist = abs(cv2.pointPolygonTest(c, (float(centre[0]), float(centre[1])), True))
        inside = cv2.pointPolygonTest(c, (float(centre[0]), float(centre[1])), False) >= 0
        key = (inside, area - 4.0 * dist * dist)
        if best_key is None or key > best_key:
            best, best_key = i, key
    if best < 0:
        return None
    outer = contours[best]
    holes = [
        contours[j]
        for j in range(len(contours))
        if hierarchy[0][j][3] == best and len(contours[j]) >= 5
    ]
    hole = Ellipse.from_contour(max(holes, key=cv2.contourArea), (x, y)) if holes else None
    return Blob(roi, Ellipse.from_contour(outer, (x, y)), hole, outer + np.array([x, y]))


def label_mask(shape: tuple[int, int], blobs: list[Blob]) -> np.ndarray:
    """A uint8 map the size of the depth map: blob k's contour, filled and grown, has label k+1."""
    mask = np.zeros(shape, np.uint8)
    for k, blob in enumerate(blobs):
        x, y, w, h = blob.roi
        drawn = np.zeros((h, w), np.uint8)  # drawn in the ROI window: the rest stays 0
        cv2.drawContours(drawn, [blob.contour - np.array([x, y])], -1, 1, thickness=cv2.FILLED)
        grow = max(3, round(MASK_GROW * max(blob.outer.a, blob.outer.b)))
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow + 1, 2 * grow + 1))
        grown = cv2.dilate(drawn, kernel)
        window = mask[y : y + h, x : x + w]
        window[(grown > 0) & (window == 0)] = k + 1
    return mask


def masked_depth(
    depth: np.ndarray, mask: np.ndarray, label: int, roi: Box, mm_per_unit: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u, v, z_mm) of the pixels of ``label`` with valid depth: mask x depth in float, no zeros."""
    x, y, w, h = roi
    window = (slice(y, y + h), slice(x, x + w))
    product = (mask[window] == label).astype(np.float64) * depth[window].astype(np.float64)
    vs, us = np.nonzero(product)
    return us + x, vs + y, product[vs, us] * mm_per_unit
