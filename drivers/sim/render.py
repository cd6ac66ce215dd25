"""Ray-cast rendering of the simulated OAK-D Pro: an 8-bit gray image and a uint16 depth map.

Physics, in the order it is applied (issue 2, section 6):

Gray
    Lambertian shading of the IR flood light at the camera (irradiance ~ cos(i) / r^2) plus ambient
    light proportional to lux. Edge pixels are supersampled 4x4, so a white rim covers a pixel
    fractionally as it would on a real sensor (single rays would alias edges to whole pixels and
    make sub-pixel edge localisation meaningless). In oneshot the projector's dot pattern, seen from
    the projector's position, adds the paper's "snowflake" speckle. Optical blur is a Gaussian whose
    sigma is smallest at the focus distance and grows with defocus |1/z - 1/z_focus| (the paper's
    Figure 4). Shot noise follows the collected electrons (so short exposures are noisier), read
    noise is added, and the result is rounded to 8 bits.
Depth
    Stereo depth noise sigma_z = z^2 / (f * B) * sigma_d (disparity noise sigma_d in pixels of the
    matching grid), so it grows as z^2 and doubles at 400P. It is spatially correlated over about a
    pixel. As on the device, each frame's disparity comes on the matcher's sub-pixel grid (1/32 px
    static, 1/8 px otherwise), and each of the mode's frames is rounded to its 1/8 mm unit
    (oak/settings.DEPTH_UNITS_PER_M) and the driver averages them in that unit. Pixels are invalid
    where the right camera or the projector cannot see the point (stereo shadow), at occluding
    edges, at grazing incidence, on most black matte material, at random (1 %), and beyond the
    device's range cap (oak/settings.MAX_RANGE_MM). That is our model of a matcher; with
    ``stereo=matched`` the depth comes from a real one instead, run on the IR pair the two cameras
    see with the projector on (stereo.py).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
import open3d as o3d

from ringlocd.drivers.oak import settings as oak_settings
from ringlocd.drivers.oak.camera import average_depth
from ringlocd.drivers.sim import stereo
from ringlocd.drivers.sim import variation as var
from ringlocd.drivers.sim.scene import ALBEDO, Scene
from ringlocd.drivers.sim.variation import ImagingParams
from ringlocd.frames import Intrinsics
from ringlocd.modes import REFERENCE_EXPOSURE_US, QualityMode

# --- the simulated device (one place for its physical constants) ------------------------------
BASELINE_MM = 75.0  # OAK-D Pro stereo baseline; the right camera sits at +x
INTRINSICS = Intrinsics(
    width=1280,
    height=800,
    fx=880.0,
    fy=880.0,
    cx=639.5,
    cy=399.5,
    depth_scale=oak_settings.DEPTH_UNITS_PER_M,
    source="simulator",
    baseline_mm=BASELINE_MM,
    matching_bias_px=0.0,  # the depth model's; stereo=matched states its matcher's (camera.py)
)
PROJECTOR_X_MM = 37.5  # the dot projector sits between the two mono cameras
DISPARITY_SIGMA_PX = 0.2  # sub-pixel matching noise of one stereo frame
DEPTH_CORRELATION_PX = 1.0  # sigma of the Gaussian that correlates neighbouring depth errors
DROPOUT = 0.01
MATTE_VALID = 0.15  # fraction of black matte pixels the stereo matcher still fills
MATTE_ALBEDO = 0.1  # below this albedo a surface counts as black matte for stereo
GRAZING_COS = 0.26  # about 75 degrees incidence: no stereo match beyond
EDGE_JUMP_MM = 1.5  # a 3x3 depth range above this is an occluding edge
FLOOD_DN = 200.0  # white (albedo 1) facing the camera at 400 mm, at the reference exposure
AMBIENT_DN_PER_LUX = 40.0 / 500.0
SPECKLE_DN = 150.0  # peak of one projector dot on white at 400 mm
ELECTRONS_PER_DN = 10.0  # at gain 1 (modes.REFERENCE_EXPOSURE_US at REFERENCE_ISO)
READ_NOISE_E = 6.0
FOCUS_MM = 400.0
BLUR_MIN_PX = 0.7
DEFOCUS_PX_MM = 1200.0  # blur sigma grows by this times |1/z - 1/z_focus|
_SUPERSAMPLE = 4


def depth_sigma_mm(
    z_mm: np.ndarray | float, mode: QualityMode, albedo: np.ndarray | float = 0.5
) -> np.ndarray:
    """The model's per-pixel depth noise sigma (mm, before rounding) of one of the mode's frames."""
    f_match = INTRINSICS.fx / mode.depth_scale_px
    a = np.asarray(albedo, dtype=float)
    dark = np.where(a < 0.3, np.sqrt(0.3 / np.maximum(a, 0.05)), 1.0)  # fewer photons, worse match
    z = np.asarray(z_mm, dtype=float)
    return z * z / (f_match * BASELINE_MM) * DISPARITY_SIGMA_PX * dark


def blur_sigma_px(z_mm: np.ndarray) -> np.ndarray:
    """Optical blur sigma in pixels at distance z: smallest at focus (paper, Figure 4)."""
    defocus = DEFOCUS_PX_MM * np.abs(1.0 / np.maximum(z_mm, 1.0) - 1.0 / FOCUS_MM)
    return np.sqrt(BLUR_MIN_PX**2 + defocus**2)


@dataclass(frozen=True)
class Hits:
    """Primary-ray results on the pixel grid."""

    t: np.ndarray  # (H, W) ray length in mm, inf where nothing was hit
    z: np.ndarray  # (H, W) depth along the optical axis, inf where nothing was hit
    albedo: np.ndarray  # (H, W)
    cos_i: np.ndarray  # (H, W) |n . d|
    radiance_flood: np.ndarray  # (H, W) flood term before flood intensity, supersampled at edges
    points: np.ndarray  # (H, W, 3) hit points in the camera frame
    ceramic: np.ndarray  # (H, W) bool: the ring's glazed ceramic (for the highlight)


class Renderer:
    """Renders one :class:`Scene` for the simulated camera. Deterministic for given inputs.

    ``imaging`` is the variation layer (variation.py); its defaults are the nominal renderer.
    ``distance_mm`` is where ``imaging.psf_px`` applies, ``seed`` picks the skin's texture.
    """

    def __init__(
        self,
        scene: Scene,
        intrinsics: Intrinsics = INTRINSICS,
        imaging: ImagingParams | None = None,
        distance_mm: float = FOCUS_MM,
        seed: int = 0,
    ) -> None:
        self.intr = intrinsics
        self.imaging = imaging or ImagingParams()
        self._distance_mm = distance_mm
        self._seed = seed
        self._rc = o3d.t.geometry.RaycastingScene()
        albedo: list[float] = []
        materials: list[str] = []
        table = {
            **ALBEDO,
            "skin": self.imaging.skin_albedo,
            "matte_black": self.imaging.surround_albedo,
        }
        for mesh in scene.meshes:
            t = o3d.t.geometry.TriangleMesh()
            t.vertex.positions = o3d.core.Tensor.from_numpy(mesh.vertices.astype(np.float32))
            t.triangle.indices = o3d.core.Tensor.from_numpy(mesh.triangles.astype(np.int32))
            gid = self._rc.add_triangles(t)
            assert gid == len(albedo)  # geometry ids are handed out in order
            albedo.append(table[mesh.material])
            materials.append(mesh.material)
        # One extra slot for misses (Open3D reports INVALID_ID, which we clip to it).
        self._albedo = np.array([*albedo, 0.0])
        self._materials = np.array([*materials, "none"])
        self._gain = var.illumination_gain(intrinsics.shape, self.imaging)
        h, w = intrinsics.shape
        u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
        self._dirs = self._directions(u, v)
        self._speckle = _speckle_pattern(self.imaging.dot_sigma_px, self.imaging.dot_density)
        # The last casts (two-step captures reuse one): with the pair (stereo=matched, pair=1) the
        # right camera's too.
        self._cache: dict[tuple[float, float, float], Hits] = {}
        self._cache_size = 2 if self.imaging.stereo == "matched" or self.imaging.pair else 1

    # --- rays ----------------------------------------------------------------------------------
    def _directions(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        i = self.intr
        d = np.stack([(u - i.cx) / i.fx, (v - i.cy) / i.fy, np.ones_like(u)], axis=-1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def _cast(self, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, ...]:
        flat = dirs.reshape(-1, 3)
        rays = np.concatenate([np.broadcast_to(origin, flat.shape), flat], axis=1)
        ans = self._rc.cast_rays(o3d.core.Tensor.from_numpy(rays.astype(np.float32)))
        t = ans["t_hit"].numpy().astype(np.float64)
        gid = ans["geometry_ids"].numpy().astype(np.int64)
        gid = np.where(np.isfinite(t), gid, len(self._albedo) - 1)
        normals = ans["primitive_normals"].numpy().astype(np.float64)
        cos_i = np.abs(np.einsum("ij,ij->i", normals, flat))
        shape = dirs.shape[:-1]
        return t.reshape(shape), gid.reshape(shape), cos_i.reshape(shape)

    def _flood(self, t: np.ndarray, albedo: np.ndarray, cos_i: np.ndarray) -> np.ndarray:
        r = np.where(np.isfinite(t), t, 1e9)
        return albedo * cos_i * (FOCUS_MM / r) ** 2

    def hits(self, origin: np.ndarray) -> Hits:
        """Cast the primary rays from ``origin`` (cached: two-step captures reuse one cast)."""
        key = (float(origin[0]), float(origin[1]), float(origin[2]))
        if key in self._cache:
            return self._cache[key]
        t, gid, cos_i = self._cast(origin, self._dirs)
        albedo = self._albedo[gid]
        flood = self._flood(t, albedo, cos_i)
        flood = self._supersample_edges(origin, gid, flood)
        z = t * self._dirs[..., 2]
        points = origin + self._dirs * np.where(np.isfinite(t), t, 0.0)[..., None]
        material = self._materials[gid]
        if self.imaging.texture > 0:
            skin = material == "skin"
            factor = var.skin_texture(points[skin], self.imaging.texture, self._seed)
            albedo = albedo.copy()
            albedo[skin] *= factor
            flood = flood.copy()
            flood[skin] *= factor
        hits = Hits(t, z, albedo, cos_i, flood, points, material == "ceramic")
        if len(self._cache) >= self._cache_size:
            del self._cache[next(iter(self._cache))]
        self._cache[key] = hits
        return hits

    def _supersample_edges(
        self, origin: np.ndarray, gid: np.ndarray, flood: np.ndarray
    ) -> np.ndarray:
        """Replace the flood term of edge pixels by the mean of 4x4 sub-pixel rays."""
        edge = np.zeros(gid.shape, dtype=bool)
        for axis in (0, 1):
            a = np.take(gid, range(1, gid.shape[axis]), axis=axis)
            b = np.take(gid, range(gid.shape[axis] - 1), axis=axis)
            fa = np.take(flood, range(1, gid.shape[axis]), axis=axis)
            fb = np.take(flood, range(gid.shape[axis] - 1), axis=axis)
            jump = (a != b) | (np.abs(fa - fb) > 0.08 * np.maximum(fa, fb) + 0.005)
            lo = [slice(None)] * 2
            hi = [slice(None)] * 2
            lo[axis] = slice(0, -1)
            hi[axis] = slice(1, None)
            edge[tuple(lo)] |= jump
            edge[tuple(hi)] |= jump
        vs, us = np.nonzero(edge)
        if len(vs) == 0:
            return flood
        offs = (np.arange(_SUPERSAMPLE) + 0.5) / _SUPERSAMPLE - 0.5
        du, dv = np.meshgrid(offs, offs)
        su = us[:, None] + du.ravel()[None, :]
        sv = vs[:, None] + dv.ravel()[None, :]
        dirs = self._directions(su, sv)
        t, gid_s, cos_i = self._cast(origin, dirs)
        sub = self._flood(t, self._albedo[gid_s], cos_i).mean(axis=1)
        out = flood.copy()
        out[vs, us] = sub
        return out

    # --- gray ----------------------------------------------------------------------------------
    def gray(
        self,
        hits: Hits,
        origin: np.ndarray,
        mode: QualityMode,
        lux: float,
        rng: np.random.Generator,
        sensor: tuple[int, int] | None = None,
    ) -> np.ndarray:
        """The 8-bit gray image for ``mode`` (projector on only in oneshot). ``sensor`` is the
        (exposure us, ISO) the driver set (drivers/oak/settings.exposure_for); None: the mode's
        own."""
        dots = mode.projector if mode.oneshot else 0.0
        return self._image(hits, origin, mode, mode.flood, dots, lux, rng, sensor)

    def _image(
        self,
        hits: Hits,
        camera: np.ndarray,
        mode: QualityMode,
        flood_on: float,
        dots_on: float,
        lux: float,
        rng: np.random.Generator,
        sensor: tuple[int, int] | None,
        noise: float | None = None,
    ) -> np.ndarray:
        """One 8-bit exposure of ``hits`` under the flood and the projector at these
        intensities. ``camera`` is the left camera's position, where the flood and the
        projector are mounted, whichever camera cast ``hits``; ``noise`` is the sensor's noise
        gain (None: the imaging's own)."""
        radiance = self._radiance(hits, camera, flood_on, dots_on, lux)
        return self._exposed(radiance, mode, rng, sensor, noise)

    def _radiance(
        self, hits: Hits, camera: np.ndarray, flood_on: float, dots_on: float, lux: float
    ) -> np.ndarray:
        """The light that reaches the sensor from ``hits`` (DN at the reference exposure, after
        the optics), the same in every exposure of a static scene (``_image``)."""
        im = self.imaging
        flood = hits.radiance_flood
        if im.specular > 0:
            flood = flood + np.where(hits.ceramic, var.specular(hits.cos_i, im.specular), 0.0)
        radiance = flood_on * FLOOD_DN * flood * self._gain
        radiance = radiance + hits.albedo * AMBIENT_DN_PER_LUX * lux
        if dots_on:
            radiance = radiance + dots_on * self._speckle_term(hits, camera)
        return self._blur(radiance * im.exposure, hits.z)

    def _exposed(
        self,
        radiance: np.ndarray,
        mode: QualityMode,
        rng: np.random.Generator,
        sensor: tuple[int, int] | None,
        noise: float | None = None,
    ) -> np.ndarray:
        """One 8-bit exposure of ``radiance`` (``_radiance``) by the mode's sensor settings."""
        im = self.imaging
        exposure_us, iso = sensor or (mode.gray_exposure_us, oak_settings.gray_iso(mode))
        # Time collects light, ISO amplifies it. The ratio is exactly 1 at the mode's own ISO,
        # so the mode's exposure renders the same bits as before there was a sensor argument.
        gain = mode.gray_gain * (iso / oak_settings.gray_iso(mode))
        gain_noise = im.noise if noise is None else noise
        return _expose(radiance, float(exposure_us), gain, rng, gain_noise, im.gamma)

    def _speckle_term(self, hits: Hits, camera: np.ndarray) -> np.ndarray:
        p = hits.points - (camera + np.array([PROJECTOR_X_MM, 0.0, 0.0]))
        z = np.where(p[..., 2] > 1.0, p[..., 2], 1.0)
        ph, pw = self._speckle.shape
        f = INTRINSICS.fx
        map_x = (f * p[..., 0] / z + pw / 2).astype(np.float32)
        map_y = (f * p[..., 1] / z + ph / 2).astype(np.float32)
        dots = cv2.remap(self._speckle, map_x, map_y, cv2.INTER_LINEAR, borderValue=0.0)
        r = np.linalg.norm(p, axis=-1)
        return SPECKLE_DN * dots * hits.albedo * hits.cos_i * (FOCUS_MM / np.maximum(r, 1.0)) ** 2

    def _blur(self, radiance: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Depth-dependent blur: a few blur levels, interpolated per pixel by its depth."""
        finite = np.isfinite(z)
        zf = np.where(finite, z, np.median(z[finite]) if finite.any() else FOCUS_MM)
        im = self.imaging
        sigma = var.psf_sigma(zf, im, self._distance_mm) if im.psf_px > 0 else blur_sigma_px(zf)
        lo, hi = float(sigma.min()), float(sigma.max())
        img = radiance.astype(np.float32)

        def blur(s: float) -> np.ndarray:
            if im.psf == "disc":
                return np.asarray(cv2.filter2D(img, -1, var.psf_kernel(s, "disc")))
            return np.asarray(cv2.GaussianBlur(img, (0, 0), s))

        if hi - lo < 0.05:
            return blur((lo + hi) / 2).astype(np.float64)
        levels = np.linspace(lo, hi, 6)
        stack = np.stack([blur(s) for s in levels])
        pos = (sigma - lo) / (levels[1] - levels[0])
        i0 = np.clip(np.floor(pos).astype(int), 0, len(levels) - 2)
        frac = pos - i0
        rows, cols = np.indices(sigma.shape)
        return (1 - frac) * stack[i0, rows, cols] + frac * stack[i0 + 1, rows, cols]

    # --- depth ---------------------------------------------------------------------------------
    def depth_and_pair(
        self,
        hits: Hits,
        origin: np.ndarray,
        mode: QualityMode,
        rng: np.random.Generator,
        lux: float = 0.0,
        sensor: tuple[int, int] | None = None,
    ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray] | None]:
        """The uint16 depth map (INTRINSICS.depth_scale units, 0 = invalid) for ``mode``,
        registered to the gray grid: the mean of the mode's frames, each rounded to the unit; and
        the IR pair of the depth step (the mean of the mode's frames, float32: DepthFrame.pair):
        in ``stereo=matched`` the one the depth was matched from, with the depth model the one
        the device would have matched (``pair``; None with ``pair=0``). ``lux`` and ``sensor``
        (as for :meth:`gray`) light and expose that pair; the depth model ignores them."""
        im = self.imaging
        if im.stereo == "matched":
            return self._matched_depth(hits, origin, mode, rng, lux, sensor)
        z = hits.z
        valid = np.isfinite(z) & (hits.cos_i >= GRAZING_COS)
        valid &= self._visible_from(hits, origin + np.array([BASELINE_MM, 0.0, 0.0]))
        valid &= self._visible_from(hits, origin + np.array([PROJECTOR_X_MM, 0.0, 0.0]))
        z, valid = var.fatten(z, valid, im.fatten_px, EDGE_JUMP_MM)
        valid &= ~_occluding_edges(z, valid)
        matte = hits.albedo < MATTE_ALBEDO
        valid &= ~matte | (rng.random(z.shape) < MATTE_VALID * mode.projector)
        valid &= rng.random(z.shape) >= DROPOUT
        valid &= ~var.cluster_mask(z.shape, im.clusters, rng)
        z, valid = var.misalign(z, valid, im.misalign_px, rng)
        s = mode.depth_scale_px
        if s > 1:  # 400P: match on the binned grid, then upsample to the gray grid
            z, valid = _bin(z, valid, s)
        albedo = hits.albedo[::s, ::s]
        sigma = depth_sigma_mm(np.where(valid, z, 0.0), mode, albedo) * im.depth_noise
        per_mm = INTRINSICS.depth_scale / 1000.0
        valid &= z <= oak_settings.MAX_RANGE_MM  # the device's threshold filter
        # Nearer than the search reaches the device matches nothing (stereo=matched's matcher
        # finds wrong matches far behind or none); the model delivers none.
        valid &= z >= mode.disparity_grid(INTRINSICS.fx, INTRINSICS.baseline_mm).nearest_mm
        z0 = np.where(valid, z, 0.0)
        frames = mode.depth_frames
        # Each frame's disparity on the device's sub-pixel grid, its depth rounded to the device's
        # unit, then the driver's mean of the frames (oak/camera.py).
        total = sum(
            np.rint(_on_disparity_grid(z0 + sigma * _correlated_noise(z.shape, rng), mode) * per_mm)
            for _ in range(frames)
        )
        out = np.where(valid, np.rint(np.asarray(total) / frames), 0.0).astype(np.uint16)
        if s > 1:
            out = np.repeat(np.repeat(out, s, axis=0), s, axis=1)
        if not im.pair:
            return out, None
        return out, _mean_pair(list(self._pair_frames(hits, origin, mode, rng, lux, sensor)), mode)

    def _matched_depth(
        self,
        hits: Hits,
        origin: np.ndarray,
        mode: QualityMode,
        rng: np.random.Generator,
        lux: float,
        sensor: tuple[int, int] | None,
    ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
        """``stereo=matched``: each of the mode's frames matched from the IR pair the device
        sees in the depth step (projector on; the flood too only in oneshot, whose one exposure
        is also the gray image), then the driver's mean (stereo.py); and the pair's mean."""
        im = self.imaging
        per_mm = INTRINSICS.depth_scale / 1000.0
        frames = []
        pairs = list(self._pair_frames(hits, origin, mode, rng, lux, sensor))
        for left, right in pairs:
            z = stereo.depth_mm(left, right, mode, self.intr.fx, BASELINE_MM)
            z = np.where(z <= oak_settings.MAX_RANGE_MM, z, 0.0)  # the device's threshold filter
            frames.append(np.rint(z * per_mm).astype(np.uint16))
        mean = average_depth(frames).astype(np.float64)
        valid = (mean > 0) & ~var.cluster_mask(mean.shape, im.clusters, rng)
        z, valid = var.misalign(mean, valid, im.misalign_px, rng)
        depth = np.where(valid, np.rint(z), 0.0).astype(np.uint16)
        return depth, _mean_pair(pairs, mode)

    def _pair_frames(
        self,
        hits: Hits,
        origin: np.ndarray,
        mode: QualityMode,
        rng: np.random.Generator,
        lux: float,
        sensor: tuple[int, int] | None,
    ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """The mode's depth-step exposures of the IR pair, left and right (8-bit, each with its
        own sensor noise): the projector's dots on the scene, the flood only in oneshot, whose
        one exposure is also the gray image. The scene holds still within a capture, so its
        light is rendered once per camera and only the sensor's noise differs frame to frame."""
        im = self.imaging
        right = self.hits(origin + np.array([BASELINE_MM, 0.0, 0.0]))
        flood = mode.flood if mode.oneshot else 0.0
        # depth_noise scales the pair's sensor noise (the matcher's input noise).
        noise = im.noise * im.depth_noise
        light = [self._radiance(h, origin, flood, mode.projector, lux) for h in (hits, right)]
        for _ in range(mode.depth_frames):
            yield (
                self._exposed(light[0], mode, rng, sensor, noise),
                self._exposed(light[1], mode, rng, sensor, noise),
            )

    def _visible_from(self, hits: Hits, eye: np.ndarray) -> np.ndarray:
        """True where the straight line from the hit point to ``eye`` is free."""
        pts = hits.points.reshape(-1, 3)
        to_eye = eye - pts
        to_eye /= np.maximum(np.linalg.norm(to_eye, axis=1, keepdims=True), 1e-9)
        start = pts + 0.02 * to_eye  # step off the surface so it does not occlude itself
        rays = np.concatenate([start, to_eye], axis=1).astype(np.float32)
        blocked = (
            self._rc.test_occlusions(o3d.core.Tensor.from_numpy(rays)).numpy().reshape(hits.z.shape)
        )
        return ~blocked


def _mean_pair(
    pairs: list[tuple[np.ndarray, np.ndarray]], mode: QualityMode
) -> tuple[np.ndarray, np.ndarray]:
    """The IR pair as the OAK driver delivers it (DepthFrame.pair): the float32 mean of the
    mode's frames, each as its matching grid holds it (stereo.as_matched)."""
    out = []
    for side in (0, 1):
        total = np.zeros(pairs[0][side].shape)
        for pair in pairs:
            total += stereo.as_matched(pair[side], mode)
        out.append((total / len(pairs)).astype(np.float32))
    return out[0], out[1]


def _occluding_edges(z: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Pixels within one of a depth discontinuity of more than EDGE_JUMP_MM.

    A discontinuity is a jump in the slope (variation.slope_jumps), not a large depth range: a
    plane seen steeply far away spans more than EDGE_JUMP_MM across three pixels, and a stereo
    matcher follows a slanted plane, while it fails where a surface ends.
    """
    edge = var.slope_jumps(z, valid, EDGE_JUMP_MM).astype(np.uint8)
    return np.asarray(cv2.dilate(edge, np.ones((3, 3), np.uint8)) > 0)


def _bin(z: np.ndarray, valid: np.ndarray, s: int) -> tuple[np.ndarray, np.ndarray]:
    h, w = z.shape
    zb = np.where(valid, z, 0.0).reshape(h // s, s, w // s, s)
    vb = valid.reshape(h // s, s, w // s, s)
    return zb.mean(axis=(1, 3)), np.asarray(vb.all(axis=(1, 3)))


def _on_disparity_grid(z: np.ndarray, mode: QualityMode) -> np.ndarray:
    """Depth ``z`` (mm, 0 = none) as the device computes it: from a disparity that the matcher
    resolves to 1 / 2^bits of a pixel of its grid (QualityMode.subpixel_bits), so depth comes in
    steps of z^2 / (f B 2^bits): 0.30 mm at 400 mm with 3 bits on the 800P grid, 1.4 mm at
    600 mm on 400P. The noise before it dithers the steps away (0.2 px against 1/8 px), as it
    does on the device unless its matching is much better than that (`depth_noise` under about
    0.5 shows the steps). Extended disparity's range is rendered on the same fine grid, the
    kinder of the two cases modes.py names (the pipeline states the coarser)."""
    scale = mode.disparity_grid(INTRINSICS.fx, INTRINSICS.baseline_mm).scale_mm
    with np.errstate(divide="ignore"):
        steps = np.rint(scale / z)
    return np.where(z > 0, scale / np.maximum(steps, 1.0), 0.0)


def _correlated_noise(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """Unit-variance Gaussian noise correlated over about DEPTH_CORRELATION_PX."""
    white = rng.standard_normal(shape).astype(np.float32)
    k = cv2.getGaussianKernel(7, DEPTH_CORRELATION_PX)
    field = cv2.sepFilter2D(white, -1, k, k, borderType=cv2.BORDER_REFLECT)
    # A separable kernel shrinks white noise's std by sum(k^2) (the 2-D kernel's L2 norm).
    return field.astype(np.float64) / float(np.sum(k**2))


def _expose(
    radiance_dn: np.ndarray,
    exposure_us: float,
    gain: float,
    rng: np.random.Generator,
    noise_gain: float = 1.0,
    gamma: float = 1.0,
) -> np.ndarray:
    """Electrons collected in ``exposure_us`` with shot and read noise, amplified by ``gain``
    (relative to REFERENCE_ISO: a mode's QualityMode.gray_gain brings its exposure back to the
    reference brightness, as the OAK driver's ISO does), the sensor's tone curve, 8-bit.
    ``noise_gain`` scales both noises (a noisier or quieter sensor)."""
    electrons = (
        np.maximum(radiance_dn, 0.0) * ELECTRONS_PER_DN * (exposure_us / REFERENCE_EXPOSURE_US)
    )
    sd = noise_gain * np.sqrt(electrons + READ_NOISE_E**2)
    noisy = electrons + rng.standard_normal(electrons.shape) * sd
    dn = var.response(noisy / ELECTRONS_PER_DN * gain, gamma)
    return np.clip(np.rint(dn), 0, 255).astype(np.uint8)


@lru_cache(maxsize=4)
def _speckle_pattern(sigma_px: float, density: float, seed: int = 7) -> np.ndarray:
    """The projector's fixed dot pattern (one per device): ``density`` dots per pixel of
    Gaussian ``sigma_px`` (variation.py: nominal, about 2 px across and one per 16 px). Shared
    by every renderer with the same pattern, so read-only."""
    rng = np.random.default_rng(seed)
    h, w = 1100, 1500
    impulses = np.zeros((h, w), np.float32)
    n = round(h * w * density)
    impulses[rng.integers(0, h, n), rng.integers(0, w, n)] = 1.0
    dots = cv2.GaussianBlur(impulses, (0, 0), sigma_px)
    out = np.asarray(dots / dots.max(), dtype=np.float32)
    out.setflags(write=False)
    return out
