"""The simulator's variation layer: imaging as a space, not a point (issue 11).

Our renderer's nominal image is one point in the space of plausible images; a real OAK-D Pro, or
another renderer, lands somewhere else in it. Each axis below is a ``sim://`` parameter (defaults:
the nominal image; since issue 11 the nominal ring has the specified 0.4 mm rounded edges, so an
old URL renders that ring, while a recorded take keeps its images) and is drawn at random by
:func:`draw` for benches and training. :data:`AXES` lists, per axis, the levels from nominal to the
end of its range that ``ringlocd bench robustness`` sweeps.

The effects are applied where the physics puts them:

- geometry (scene.py): the rounded edges of the ceramic (``fillet_mm``), the surround's width and
  reflectance, a needle in the first ring's hole;
- radiance (render.py, before the optics): skin texture, the glazed highlight, the flood's hot spot
  and vignetting;
- optics: the PSF (``psf_px`` at the ring's distance, Gaussian or defocus disc, ``focus_mm``);
- sensor: exposure, response gamma, noise gain;
- depth: noise gain, stereo edge fattening, clustered dropouts, misregistration to the gray grid,
  and motion of the body between the gray and the depth step (camera.py).
- the projector's dots (render.py), in oneshot's gray image only: their size and density.

Everything here is a pure function of its inputs and the generator it is handed.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

import cv2
import numpy as np

from ringlocd.geometry import SURROUND_OUTER_RADIUS_MM


@dataclass(frozen=True)
class ImagingParams:
    """URL parameters of the variation layer. Every default is the nominal renderer."""

    # Optics. psf_px = 0 keeps the nominal depth-dependent blur (sharpest at 400 mm); otherwise it
    # is the PSF sigma at the scene's distance, growing with defocus from focus_mm.
    psf_px: float = field(default=0.0, metadata={"range": (0.0, 4.0)})
    psf: str = field(default="gauss", metadata={"choices": ("gauss", "disc")})
    focus_mm: float = field(default=400.0, metadata={"range": (250.0, 800.0)})
    # Illumination: the flood's hot spot (peak gain above 1 at its centre) and vignetting (the
    # fraction lost at the image corners).
    hotspot: float = field(default=0.0, metadata={"range": (0.0, 1.5)})
    vignette: float = field(default=0.0, metadata={"range": (0.0, 0.6)})
    # Sensor: exposure gain (0.25: a ring at about 40 DN; 2: clipped ceramic), response gamma,
    # and a gain on shot and read noise.
    exposure: float = field(default=1.0, metadata={"range": (0.1, 4.0)})
    gamma: float = field(default=1.0, metadata={"range": (0.5, 2.0)})
    noise: float = field(default=1.0, metadata={"range": (0.0, 5.0)})
    # Ring and skin.
    specular: float = field(default=0.0, metadata={"range": (0.0, 2.0)})
    # The nominal ring is the specified one (0.3-0.5 mm rounded top edges, geometry.RING), not a
    # sharp-edged ideal: a rounded edge moves the gray edges the pipeline measures (fillet.py).
    fillet_mm: float = field(default=0.4, metadata={"range": (0.0, 0.8)})
    surround_mm: float = field(default=SURROUND_OUTER_RADIUS_MM, metadata={"range": (13.0, 30.0)})
    surround_albedo: float = field(default=0.04, metadata={"range": (0.01, 0.4)})
    texture: float = field(default=0.0, metadata={"range": (0.0, 1.0)})
    # The skin's near-infrared reflectance at 850 nm: about 0.35 for the darkest skin, 0.65 for
    # fair skin (melanin absorbs far less there than in visible light); the bench sweeps 0.3 and
    # 0.7, a little beyond both.
    skin_albedo: float = field(default=0.5, metadata={"range": (0.2, 0.8)})
    # A needle in the first ring's hole, its tip on the entry point, as during the puncture the
    # navigation guides: its diameter (0: none; 18 G is 1.27 mm, a 14 G biopsy or ablation
    # needle 2.1 mm) and its angle from the ring's axis (the hole's 10 mm leave room for about
    # 40 degrees). Steel, seen diffusely (scene.ALBEDO).
    needle_mm: float = field(default=0.0, metadata={"range": (0.0, 3.0)})
    needle_deg: float = field(default=20.0, metadata={"range": (0.0, 40.0)})
    # How close the objects lie, edge to edge (mm between neighbouring footprints: a ring's rim,
    # or its surround's, a look-alike's edge), on the skin. Negative: the body's slot layout,
    # neighbours 60-65 mm apart centre to centre (rings about 20 mm apart edge to edge with the
    # nominal surround, 40 without, jittered by up to 5 mm). A clinician may place markers
    # closer, around one planned entry; at 1 mm two rings without a surround nearly touch (0:
    # they do). Rings in a row across the body, look-alikes in a row below (scene.py).
    gap_mm: float = field(default=-1.0, metadata={"range": (-1.0, 60.0)})
    # Depth.
    depth_noise: float = field(default=1.0, metadata={"range": (0.0, 5.0)})
    fatten_px: int = field(default=0, metadata={"range": (0, 4)})
    clusters: float = field(default=0.0, metadata={"range": (0.0, 1.0)})
    misalign_px: float = field(default=0.0, metadata={"range": (0.0, 2.0)})
    # What the camera states as its registration sigma (px); negative: the truth, misalign_px/sqrt2.
    # A real device whose registration was never measured states 0.3 (frames.Intrinsics).
    stated_registration_px: float = field(default=-1.0, metadata={"range": (-1.0, 2.0)})
    motion_mm: float = field(default=0.0, metadata={"range": (-5.0, 5.0)})
    # Where depth comes from: "model", the true depth with the errors above (render.py); or
    # "matched", a block matcher run on the IR pair rendered with the projector's dots
    # (stereo.py), whose errors are the matcher's own. Then depth_noise scales the pair's sensor
    # noise, fatten_px does not apply, and the clusters and misalignment apply to its result.
    stereo: str = field(default="model", metadata={"choices": ("model", "matched")})
    # Whether the depth model's frames carry the IR pair of their depth step (DepthFrame.pair),
    # as the OAK driver's always do (drivers/oak/camera.py); stereo=matched always has it. Off
    # by default: rendering it costs two more images per capture, and most tests and the
    # daemon's demo look at the depth alone. The benches turn it on, so that they measure the
    # path the device's frames take (pipeline/pair.py; refine._better_top).
    pair: bool = False
    # The projector's dots, which only oneshot's gray image shows (its depth step has them in
    # every mode: the depth model does not render them, stereo=matched matches them): one dot's
    # Gaussian sigma and how many dots per pixel, both on the projector's grid (close to the
    # camera's at any distance). Nominal: about 2 px across, one per 16 px. The OAK-D Pro's own
    # pattern has not been measured here, so the bench sweeps both toward larger and sparser
    # dots (in oneshot: the matrix's stereo=matched cell keeps the nominal pattern).
    dot_sigma_px: float = field(default=0.7, metadata={"range": (0.4, 3.0), "shows_in": "oneshot"})
    dot_density: float = field(
        default=0.0625, metadata={"range": (0.005, 0.15), "shows_in": "oneshot"}
    )


# The bench's sweep: per axis, levels from nominal to the end of the range.
AXES: dict[str, tuple[Any, ...]] = {
    "psf_px": (0.5, 1.2, 1.8, 2.5),
    "psf": ("gauss", "disc"),
    "hotspot": (0.0, 0.5, 1.0),
    "vignette": (0.0, 0.25, 0.5),
    "exposure": (1.0, 0.5, 0.25, 2.0),
    "gamma": (0.7, 1.0, 1.4),
    "noise": (0.5, 1.0, 2.0, 3.0),
    "specular": (0.0, 0.5, 1.0),
    "fillet_mm": (0.0, 0.3, 0.5),
    "surround_albedo": (0.04, 0.15, 0.3),
    "surround_mm": (14.0, 18.0, 26.0),
    "texture": (0.0, 0.5, 1.0),
    "skin_albedo": (0.5, 0.3, 0.7),
    "needle_mm": (0.0, 1.3, 2.5),
    "gap_mm": (-1.0, 10.0, 4.0, 1.0),
    "depth_noise": (0.5, 1.0, 2.0, 3.0),
    "fatten_px": (0, 1, 2, 3),
    "clusters": (0.0, 0.5, 1.0),
    "misalign_px": (0.0, 0.5, 1.0),
    "stated_registration_px": (0.3, 0.6),
    "motion_mm": (0.0, 1.0, 2.0),
    "stereo": ("model", "matched"),
    "dot_sigma_px": (0.7, 1.2, 1.8),
    "dot_density": (0.0625, 0.03, 0.015),
}


def shows_in(axis: str) -> str | None:
    """The one quality mode whose images an axis changes (None: every mode's): the bench sweeps
    such an axis in that mode."""
    meta = ImagingParams.__dataclass_fields__[axis].metadata
    return meta.get("shows_in")


def draw(rng: np.random.Generator) -> dict[str, Any]:
    """One random point of the whole space, as URL parameter values (the bench's "mixed" row)."""
    return {
        "psf_px": round(float(rng.uniform(0.5, 2.5)), 3),
        "psf": "disc" if rng.random() < 0.3 else "gauss",
        "focus_mm": round(float(rng.uniform(300.0, 700.0)), 1),
        "hotspot": round(float(rng.uniform(0.0, 1.0)), 3),
        "vignette": round(float(rng.uniform(0.0, 0.5)), 3),
        "exposure": round(float(np.exp(rng.uniform(np.log(0.25), np.log(2.0)))), 3),
        "gamma": round(float(rng.uniform(0.7, 1.4)), 3),
        "noise": round(float(np.exp(rng.uniform(np.log(0.5), np.log(3.0)))), 3),
        "specular": round(float(rng.uniform(0.0, 1.0)), 3),
        "fillet_mm": round(float(rng.uniform(0.0, 0.5)), 3),
        "surround_mm": round(float(rng.uniform(14.0, 26.0)), 1),
        "surround_albedo": round(float(rng.uniform(0.02, 0.3)), 3),
        "texture": round(float(rng.uniform(0.0, 1.0)), 3),
        "depth_noise": round(float(np.exp(rng.uniform(np.log(0.5), np.log(3.0)))), 3),
        "fatten_px": int(rng.integers(0, 4)),
        "clusters": round(float(rng.uniform(0.0, 1.0)), 3),
        "misalign_px": round(float(rng.uniform(0.0, 1.0)), 3),
        "motion_mm": round(float(rng.uniform(-2.0, 2.0)), 3),
        "dot_sigma_px": round(float(rng.uniform(0.5, 2.0)), 3),
        "dot_density": round(float(np.exp(rng.uniform(np.log(0.012), np.log(0.08)))), 4),
    }


def draw_later(rng: np.random.Generator) -> dict[str, Any]:
    """The axes added since the bench's mixed row was first drawn (the skin's reflectance; a
    needle in one scene of two), as URL parameter values. Drawn apart from :func:`draw`, after a
    scene's other draws, so the mixed scenes keep every other value they had."""
    values: dict[str, Any] = {"skin_albedo": round(float(rng.uniform(0.3, 0.7)), 3)}
    needle = rng.random() < 0.5
    # Drawn either way, so every scene takes as many draws from ``rng``.
    mm, deg = round(float(rng.uniform(1.3, 2.5)), 2), round(float(rng.uniform(0.0, 40.0)), 1)
    if needle:
        values.update(needle_mm=mm, needle_deg=deg)
    return values


def draw_layout(rng: np.random.Generator) -> dict[str, Any]:
    """How close the objects lie (``gap_mm``): in one scene of two 0-20 mm edge to edge, in the
    other the body's slot layout (no value). Drawn after every other draw of a scene, so the
    scenes drawn before it keep every other value they had."""
    close = rng.random() < 0.5
    gap = round(float(rng.uniform(0.0, 20.0)), 1)  # drawn either way, as in draw_later
    return {"gap_mm": gap} if close else {}


def draw_stereo(rng: np.random.Generator) -> str:
    """Where a random scene's depth comes from: the depth model or the matcher, one in two.
    Drawn apart from :func:`draw` and after a scene's other draws, so the bench's mixed scenes
    drawn before the matcher existed keep every other value they had."""
    return "matched" if rng.random() < 0.5 else "model"


def imaging_of(params: object) -> ImagingParams:
    """The ImagingParams part of a SimParams (which inherits these fields)."""
    return ImagingParams(**{f.name: getattr(params, f.name) for f in fields(ImagingParams)})


# --- optics ------------------------------------------------------------------------------------
def psf_kernel(sigma_px: float, shape: str) -> np.ndarray:
    """A normalised PSF of standard deviation ``sigma_px`` per axis: Gaussian or defocus disc.

    A uniform disc of radius R has a per-axis standard deviation R/2, so the disc that matches a
    Gaussian's sigma has R = 2 sigma (its edge is then wider than the Gaussian's, which is the
    point: a defocused lens spreads light evenly, not into a bell).
    """
    if shape == "disc":
        r = max(2.0 * sigma_px, 0.5)
        n = int(np.ceil(r)) + 1
        ax = np.arange(-n, n + 1, dtype=np.float64)
        # 4x4 supersampled coverage so small discs are round, not a plus sign.
        sub = (np.arange(4) + 0.5) / 4 - 0.5
        xx = ax[None, :, None, None] + sub[None, None, None, :]
        yy = ax[:, None, None, None] + sub[None, None, :, None]
        k = ((xx**2 + yy**2) <= r * r).mean(axis=(2, 3))
    else:
        n = int(np.ceil(4 * max(sigma_px, 0.3)))
        g = cv2.getGaussianKernel(2 * n + 1, max(sigma_px, 0.3)).astype(np.float64)
        k = g @ g.T
    return np.asarray(k / k.sum(), dtype=np.float32)


def psf_sigma(z_mm: np.ndarray, p: ImagingParams, distance_mm: float) -> np.ndarray:
    """Per-pixel PSF sigma with ``psf_px`` at ``distance_mm``, growing with defocus elsewhere."""
    from ringlocd.drivers.sim.render import DEFOCUS_PX_MM  # one place for the lens constant

    def defocus(z: np.ndarray | float) -> np.ndarray:
        return np.asarray(DEFOCUS_PX_MM * np.abs(1.0 / np.maximum(z, 1.0) - 1.0 / p.focus_mm))

    base2 = max(p.psf_px**2 - float(defocus(distance_mm)) ** 2, 0.3**2)
    return np.asarray(np.sqrt(base2 + defocus(z_mm) ** 2))


# --- illumination -------------------------------------------------------------------------------
def illumination_gain(shape: tuple[int, int], p: ImagingParams) -> np.ndarray:
    """Flood gain per pixel: a hot spot off the image centre and vignetting toward the corners."""
    h, w = shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    hu, hv = (w - 1) / 2, (h - 1) / 2
    r2 = ((u - hu) ** 2 + (v - hv) ** 2) / (hu**2 + hv**2)  # 1 at the corners
    gain = 1.0 - p.vignette * r2
    if p.hotspot > 0:  # an LED's lobe, centred a little up and left of the optical axis
        d2 = ((u - 0.42 * w) ** 2 + (v - 0.4 * h) ** 2) / (0.22 * w) ** 2
        gain = gain * (1.0 + p.hotspot * np.exp(-0.5 * d2))
    return gain


def specular(cos_i: np.ndarray, strength: float) -> np.ndarray:
    """The glazed ceramic's highlight, relative to the flood's diffuse term (flood at the camera,
    so the mirror direction is where the surface faces the camera: a Phong lobe in cos i)."""
    return np.asarray(strength * np.power(np.clip(cos_i, 0.0, 1.0), 60.0))


def skin_texture(points: np.ndarray, strength: float, seed: int) -> np.ndarray:
    """Albedo factor of the skin at 3D points (mm): mottling, freckles, hairs, a tape edge, folds.

    A function of the point on the body, not of the pixel, so it moves with the body and the same
    spot looks the same from frame to frame.
    """
    if strength <= 0:
        return np.ones(points.shape[:-1])
    rng = np.random.default_rng([seed, 11])
    p = points.reshape(-1, 3)
    f = np.ones(len(p))
    # Mottling: a few random plane waves of 6-30 mm wavelength.
    for _ in range(6):
        k = rng.normal(size=3)
        k *= 2 * np.pi / rng.uniform(6.0, 30.0) / np.linalg.norm(k)
        f *= 1.0 + 0.05 * strength * np.sin(p @ k + rng.uniform(0, 2 * np.pi))
    # Freckles: in a 5 mm lattice, some cells hold a dark spot of 0.5-1.5 mm radius.
    cell = 5.0
    idx = np.floor(p / cell).astype(np.int64)
    h = (idx[:, 0] * 73856093) ^ (idx[:, 1] * 19349663) ^ (idx[:, 2] * 83492791) ^ seed
    u1 = (h % 1000) / 1000.0
    u2 = ((h // 1000) % 1000) / 1000.0
    spot = u1 < 0.12 * strength
    centre = (idx + 0.5) * cell
    radius = 0.5 + u2
    f[spot & (np.linalg.norm(p - centre, axis=1) < radius)] *= 0.55
    # Hairs (0.15 mm dark lines), folds (1 mm shaded lines) and a tape edge (brighter half-plane).
    centre0 = np.median(p[np.isfinite(p).all(axis=1)], axis=0) if len(p) else np.zeros(3)
    sq = np.einsum("ij,ij->i", p, p)
    for count, width, factor in ((int(40 * strength), 0.15, 0.5), (int(4 * strength), 1.0, 0.75)):
        for _ in range(count):
            a = centre0 + rng.uniform(-150, 150, size=3) * [1, 1, 0.2]
            d = rng.normal(size=3)
            d /= np.linalg.norm(d)
            # |p - a|^2 and (p - a).d from one product with [a d]: the distance to the hair's
            # line without an N x 3 temporary per hair (this loop dominated a textured render).
            pa, pd = (p @ np.stack([a, d], axis=1)).T
            along = pd - a @ d
            dist_sq = sq - 2.0 * pa + a @ a - along * along
            f[(dist_sq < (width / 2) ** 2) & (np.abs(along) < rng.uniform(10, 60))] *= factor
    if strength >= 0.5:
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        f[(p - centre0) @ n > rng.uniform(-30, 30)] *= 1.0 + 0.25 * strength
    return np.asarray(f.reshape(points.shape[:-1]))


# --- sensor -------------------------------------------------------------------------------------
def response(dn: np.ndarray, gamma: float) -> np.ndarray:
    """The sensor and ISP's tone curve on 0..255 values: gamma < 1 lifts the darks."""
    if gamma == 1.0:
        return dn
    return np.asarray(255.0 * np.power(np.clip(dn, 0.0, 255.0) / 255.0, gamma))


# --- depth --------------------------------------------------------------------------------------
def slope_jumps(z: np.ndarray, valid: np.ndarray, jump_mm: float) -> np.ndarray:
    """Where the depth's slope jumps by more than ``jump_mm`` (the second difference along a row
    or a column): where a surface ends, not where a continuous one is seen steeply."""
    zf = np.where(valid, z, np.nan)
    edge = np.zeros(z.shape, dtype=bool)
    with np.errstate(invalid="ignore"):
        edge[:, 1:-1] |= np.abs(zf[:, 2:] - 2 * zf[:, 1:-1] + zf[:, :-2]) > jump_mm
        edge[1:-1, :] |= np.abs(zf[2:, :] - 2 * zf[1:-1, :] + zf[:-2, :]) > jump_mm
    return edge


def fatten(z: np.ndarray, valid: np.ndarray, px: int, jump_mm: float) -> tuple[np.ndarray, ...]:
    """Stereo edge fattening: near surfaces spread ``px`` pixels over the far side of an edge.

    Block matching assigns a window that straddles an edge the disparity of its stronger, nearer
    texture, so foreground depth bleeds outward by about half the matching window.
    """
    if px <= 0:
        return z, valid
    near = np.where(valid, z, 1e6).astype(np.float32)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    eroded = cv2.erode(near, k).astype(np.float64)
    # Only near a discontinuity: a plane seen steeply is a continuous surface, which block
    # matching follows without bias, although its depth changes by more than jump_mm across the
    # window.
    near_edge = cv2.dilate(slope_jumps(z, valid, jump_mm).astype(np.uint8), k) > 0
    # A pixel of a steep face within px of a wall has nearer pixels of its own plane in the
    # window: z - eroded is then its slope times up to px, not a discontinuity. Only a step
    # beyond what the pixel's own slope explains is one.
    take = valid & near_edge & (z - eroded > jump_mm + own_slope(z, valid) * px) & (eroded < 1e5)
    return np.where(take, eroded, z), valid


def own_slope(z: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Each pixel's depth slope (mm per px) on its own surface: per axis the smaller of the two
    one-sided differences, so a neighbour across an edge does not count."""
    zf = np.where(valid, z, np.nan)
    slope = []
    for axis in (0, 1):
        d = np.abs(np.diff(zf, axis=axis))
        pad = [(0, 0), (0, 0)]
        pad[axis] = (1, 0)
        before = np.pad(d, pad, constant_values=np.nan)
        pad[axis] = (0, 1)
        after = np.pad(d, pad, constant_values=np.nan)
        slope.append(np.fmin(before, after))
    with np.errstate(invalid="ignore"):
        return np.nan_to_num(np.hypot(slope[0], slope[1]), nan=0.0)


def cluster_mask(shape: tuple[int, int], density: float, rng: np.random.Generator) -> np.ndarray:
    """True where clustered dropouts remove depth: blobs of 2-12 px, ``density`` up to ~3 %."""
    if density <= 0:
        return np.zeros(shape, dtype=bool)
    h, w = shape
    n = int(density * h * w / 400)
    out = np.zeros(shape, np.uint8)
    for x, y, r in zip(
        rng.integers(0, w, n), rng.integers(0, h, n), rng.uniform(1.0, 6.0, n), strict=True
    ):
        cv2.circle(out, (int(x), int(y)), round(float(r)), 1, thickness=-1)
    return out > 0


def misalign(
    z: np.ndarray, valid: np.ndarray, px: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """The depth map resampled ``px`` pixels off the gray grid, in a random direction.

    Linear interpolation mixes depth across edges, as a real registration does.
    """
    if px <= 0:
        return z, valid
    a = rng.uniform(0, 2 * np.pi)
    dx, dy = px * np.cos(a), px * np.sin(a)
    h, w = z.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    zf = np.where(valid, z, 0.0).astype(np.float32)
    mx, my = u + np.float32(dx), v + np.float32(dy)
    zs = cv2.remap(zf, mx, my, cv2.INTER_LINEAR, borderValue=0.0)
    vs = cv2.remap(valid.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderValue=0.0)
    return zs.astype(np.float64), vs > 0.999
