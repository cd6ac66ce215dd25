"""The simulated scene: a soft curved abdomen on a CT bed, ring markers and look-alikes.

Pure geometry (numpy only). Every object is a closed triangle mesh in the camera optical frame
(mm, x right, y down, z forward), tagged with a material the renderer shades.

The abdomen is a cylinder of radius ``radius_mm`` (axis along the image's vertical, head to foot)
with a few gentle Gaussian bumps, rotated by ``tilt_deg`` about the camera's x axis around the
point ``distance_mm`` straight ahead. A rigid ring cannot follow the skin's curvature, so the skin
is pressed flat under each object: inside the object's footprint the height field is exactly the
tangent plane at the object's centre, blending back to the natural surface a few mm outside. That
makes the ground truth exact: the entry point is on that plane, the hole floor is that plane.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ringlocd import geometry as g
from ringlocd.drivers.sim.params import SimParams
from ringlocd.errors import ConfigError
from ringlocd.frames import DistractorTruth, MarkerTruth, Truth

# Near-infrared reflectance (the OAK-D Pro monos see the 850 nm flood and ambient light). The
# skin's is an axis of the variation layer (variation.ImagingParams.skin_albedo, 0.5 nominal).
ALBEDO = {
    "bed": 0.30,
    "ceramic": 0.90,
    "matte_black": 0.04,
    "sticker": 0.85,
    "foam": 0.80,
    "snap": 0.35,
    "needle": 0.35,  # steel: its glints aside, a dull grey to a diffuse flood
}
_NEEDLE_LENGTH_MM = 100.0  # what the view holds of it short of the hub and the hand

_SEGMENTS = 256  # chord error on the 12 mm rim: 12 * (1 - cos(pi / 256)) < 0.001 mm
_BODY_STEP_MM = 1.5
_BED_DEPTH_MM = 260.0  # bed surface behind the skin apex, along the body axis
# The skin's mesh: this share of the body's radius either side across it, and this far either
# way along it.
_SKIN_ACROSS = 0.9
_SKIN_ALONG_MM = 400.0
_PAD_MM = 0.5  # the skin is pressed flat this far beyond an object's footprint
_BLEND_MM = 5.0  # and returns to its natural shape over this distance beyond that
# Candidate object centres on the skin (body-frame x, y in mm); ring 0 takes the first.
_SLOTS = (
    (0, 0), (65, 0), (-65, 0), (0, 60), (0, -60), (65, 60),
    (-65, -60), (65, -60), (-65, 60), (0, 120), (0, -120),
)  # fmt: skip


@dataclass(frozen=True)
class Mesh:
    """A closed triangle mesh with one material."""

    material: str
    vertices: np.ndarray  # (n, 3) float64, camera frame, mm
    triangles: np.ndarray  # (m, 3) int32


@dataclass(frozen=True)
class Placement:
    """Where an object sits: centre of its skin-side face, its axis toward the camera, a basis."""

    kind: str  # ring, sticker, electrode (a needle is placed too, but is no object on the skin)
    centre: np.ndarray  # (3,)
    axis: np.ndarray  # (3,) unit, from the skin toward the camera
    e1: np.ndarray  # (3,) unit, in the skin plane
    e2: np.ndarray  # (3,) unit, in the skin plane


@dataclass(frozen=True)
class Scene:
    """Meshes to render, the objects placed on the skin, and the breathing direction."""

    meshes: tuple[Mesh, ...]
    placements: tuple[Placement, ...]
    body_normal: np.ndarray  # unit, toward the camera: the body moves along it when breathing

    def truth(self, offset_mm: float = 0.0) -> Truth:
        """Ground truth with the body moved ``offset_mm`` along ``body_normal`` (breathing)."""
        shift = offset_mm * self.body_normal
        markers = []
        distractors = []
        for p in self.placements:
            centre = tuple(float(c) for c in p.centre + shift)
            axis = tuple(float(c) for c in p.axis)
            if p.kind == "ring":
                markers.append(MarkerTruth(entry_point_mm=centre, normal=axis))  # type: ignore[arg-type]
            else:
                distractors.append(DistractorTruth(p.kind, centre, axis))  # type: ignore[arg-type]
        return Truth(markers=tuple(markers), distractors=tuple(distractors))


def _rot_x(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


class _Skin:
    """The body surface as a height field h(x, y) in the body frame (z away from the camera);
    ``flat`` makes it a plate (a phantom)."""

    def __init__(self, radius: float, rng: np.random.Generator, flat: bool = False) -> None:
        self.radius = radius
        self.flat = flat
        n = 6
        self.bump_xy = rng.uniform([-150, -250], [150, 250], size=(n, 2))
        self.bump_sigma = rng.uniform(30, 70, size=n)
        self.bump_amp = rng.uniform(-3.0, 3.0, size=n)
        # (point, normal, footprint radius): pressed flat to _PAD_MM beyond it, then blended
        self.flats: list[tuple[np.ndarray, np.ndarray, float]] = []

    def natural(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        if self.flat:
            return np.zeros(np.broadcast(x, y).shape)
        r = self.radius
        h = r - np.sqrt(np.maximum(r * r - x * x, 1e-6))
        for (bx, by), s, a in zip(self.bump_xy, self.bump_sigma, self.bump_amp, strict=True):
            h = h + a * np.exp(-((x - bx) ** 2 + (y - by) ** 2) / (2 * s * s))
        return h

    def natural_normal(self, x: float, y: float) -> np.ndarray:
        """Unit normal toward the camera (-z side) of the natural skin, by central differences."""
        e = 1e-3
        hx = self.natural(np.array(x + e), np.array(y)) - self.natural(np.array(x - e), np.array(y))
        hy = self.natural(np.array(x), np.array(y + e)) - self.natural(np.array(x), np.array(y - e))
        n = np.array([float(hx) / (2 * e), float(hy) / (2 * e), -1.0])
        return n / np.linalg.norm(n)

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The skin with every footprint pressed flat onto its tangent plane."""
        h = self.natural(x, y)
        for p, n, footprint in self.flats:
            plane = p[2] - (n[0] * (x - p[0]) + n[1] * (y - p[1])) / n[2]
            d = np.hypot(x - p[0], y - p[1])
            t = np.clip((d - (footprint + _PAD_MM)) / _BLEND_MM, 0.0, 1.0)
            w = 1.0 - t * t * (3 - 2 * t)  # smoothstep: 1 inside the footprint, 0 past the blend
            h = w * plane + (1 - w) * h
        # A neighbour nearer than its blend (ImagingParams.gap_mm; or, on the body's slots, four
        # or more objects with surrounds over about 24 mm) has bent this footprint's edge toward
        # its own plane: each footprint is pressed flat again, as the object holds it. Where no
        # blend reached into a footprint this changes no bit (the blend's weight there was 1).
        for p, n, footprint in self.flats:
            inside = np.hypot(x - p[0], y - p[1]) <= footprint
            plane = p[2] - (n[0] * (x - p[0]) + n[1] * (y - p[1])) / n[2]
            h = np.where(inside, plane, h)
        return h


def _grid_mesh(xs: np.ndarray, ys: np.ndarray, zs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and triangles of a height field sampled on the grid xs x ys."""
    gx, gy = np.meshgrid(xs, ys)
    verts = np.stack([gx, gy, zs], axis=-1).reshape(-1, 3)
    ny, nx = gx.shape
    idx = np.arange(ny * nx).reshape(ny, nx)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    tris = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)])
    return verts, tris.astype(np.int32)


def annulus_solid(r_in: float, r_out: float, w0: float, w1: float) -> tuple[np.ndarray, np.ndarray]:
    """A closed annulus (or disc when r_in == 0) between heights w0 and w1, in local (u, v, w)."""
    ang = np.linspace(0.0, 2 * np.pi, _SEGMENTS, endpoint=False)
    ring = np.stack([np.cos(ang), np.sin(ang)], 1)
    n = _SEGMENTS
    rows = [r_out * ring]
    if r_in > 0:
        rows.append(r_in * ring)
    rims = []
    for w in (w0, w1):
        for pts in rows:
            rims.append(np.column_stack([pts, np.full(n, w)]))
    verts = np.concatenate(rims)
    nxt = (np.arange(n) + 1) % n
    cur = np.arange(n)
    tris = []

    def band(i0: int, i1: int, flip: bool) -> None:
        a, b, c, d = i0 * n + cur, i0 * n + nxt, i1 * n + cur, i1 * n + nxt
        t = np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)])
        tris.append(t[:, ::-1] if flip else t)

    if r_in > 0:  # rims: 0 outer@w0, 1 inner@w0, 2 outer@w1, 3 inner@w1
        band(0, 2, False)  # outer wall
        band(1, 3, True)  # inner wall
        band(2, 3, False)  # top face
        band(0, 1, True)  # bottom face
    else:  # rims: 0 outer@w0, 1 outer@w1; caps are fans around two centre vertices
        band(0, 1, False)
        centres = np.array([[0.0, 0.0, w0], [0.0, 0.0, w1]])
        c0, c1 = len(verts), len(verts) + 1
        verts = np.concatenate([verts, centres])
        tris.append(np.stack([np.full(n, c1), n + cur, n + nxt], 1))
        tris.append(np.stack([np.full(n, c0), nxt, cur], 1))
    return verts, np.concatenate(tris).astype(np.int32)


def revolved_solid(profile: list[tuple[float, float]]) -> tuple[np.ndarray, np.ndarray]:
    """A closed solid of revolution from a closed cross-section ``profile`` of (r, w) points,
    none on the axis, in local (u, v, w)."""
    ang = np.linspace(0.0, 2 * np.pi, _SEGMENTS, endpoint=False)
    n, m = _SEGMENTS, len(profile)
    prof = np.asarray(profile, dtype=float)
    verts = np.concatenate(
        [np.column_stack([r * np.cos(ang), r * np.sin(ang), np.full(n, w)]) for r, w in prof]
    )
    cur, nxt = np.arange(n), (np.arange(n) + 1) % n
    tris = []
    for j in range(m):
        a, b = j * n + cur, j * n + nxt
        c, d = ((j + 1) % m) * n + cur, ((j + 1) % m) * n + nxt
        tris.append(np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)]))
    return verts, np.concatenate(tris).astype(np.int32)


def ring_solid(fillet_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """The ceramic ring; with ``fillet_mm`` > 0 its top edges are rounded by that radius."""
    ri, ro, h = g.RING.hole_radius_mm, g.RING.outer_radius_mm, g.RING.height_mm
    if fillet_mm <= 0:
        return annulus_solid(ri, ro, 0.0, h)
    f = fillet_mm
    arc = np.linspace(0.0, np.pi / 2, 5)
    profile = [(ri, 0.0), (ro, 0.0)]
    profile += [(ro - f + f * np.cos(a), h - f + f * np.sin(a)) for a in arc]
    profile += [(ri + f - f * np.cos(a), h - f + f * np.sin(a)) for a in arc[::-1]]
    return revolved_solid(profile)


def _place(p: Placement, local: tuple[np.ndarray, np.ndarray], material: str) -> Mesh:
    v, t = local
    world = p.centre + v[:, :1] * p.e1 + v[:, 1:2] * p.e2 + v[:, 2:3] * p.axis
    return Mesh(material, world, t)


def _object_meshes(p: Placement, params: SimParams) -> list[Mesh]:
    if p.kind == "ring":
        meshes = [_place(p, ring_solid(params.fillet_mm), "ceramic")]
        if params.surround:
            meshes.append(
                _place(
                    p,
                    annulus_solid(
                        g.RING.outer_radius_mm + 0.05,
                        params.surround_mm,
                        0.0,
                        g.SURROUND_THICKNESS_MM,
                    ),
                    "matte_black",
                )
            )
        return meshes
    if p.kind == "sticker":
        return [
            _place(
                p,
                annulus_solid(
                    g.STICKER_HOLE_RADIUS_MM, g.STICKER_OUTER_RADIUS_MM, 0.0, g.STICKER_THICKNESS_MM
                ),
                "sticker",
            )
        ]
    foam = annulus_solid(0.0, g.ELECTRODE_RADIUS_MM, 0.0, g.ELECTRODE_THICKNESS_MM)
    snap = annulus_solid(
        0.0,
        g.ELECTRODE_SNAP_RADIUS_MM,
        g.ELECTRODE_THICKNESS_MM - 0.01,
        g.ELECTRODE_THICKNESS_MM + g.ELECTRODE_SNAP_HEIGHT_MM,
    )
    return [_place(p, foam, "foam"), _place(p, snap, "snap")]


def _needle(ring: Placement, params: SimParams, azimuth: float) -> Mesh:
    """A needle of ``params.needle_mm`` across, its tip on ``ring``'s entry point, leaning
    ``params.needle_deg`` from the ring's axis toward ``azimuth`` in the ring's plane."""
    lean = np.deg2rad(params.needle_deg)
    side = np.cos(azimuth) * ring.e1 + np.sin(azimuth) * ring.e2
    axis = np.cos(lean) * ring.axis + np.sin(lean) * side
    e1 = side - axis * float(side @ axis)
    e1 /= np.linalg.norm(e1)
    along = Placement("needle", ring.centre, axis, e1, np.cross(axis, e1))
    return _place(along, annulus_solid(0.0, params.needle_mm / 2, 0.0, _NEEDLE_LENGTH_MM), "needle")


def _footprint(kind: str, params: SimParams) -> float:
    if kind == "ring":
        return params.surround_mm if params.surround else g.RING.outer_radius_mm
    if kind == "sticker":
        return g.STICKER_OUTER_RADIUS_MM
    return g.ELECTRODE_RADIUS_MM


def _gap_layout(kinds: list[str], params: SimParams, skin: _Skin) -> list[np.ndarray]:
    """Object centres (body-frame x, y) with ``params.gap_mm`` between neighbouring footprints,
    edge to edge on the skin: the rings in a row across the body, ring 0 in the middle and the
    others alternately right and left of it, and the look-alikes in a row below it, the same way.
    The rows lie as far apart as the widest footprint of each and the gap need, so no look-alike
    comes nearer a ring than the gap (the body's bumps aside, which tilt the footprints by a
    degree or so). Raises ConfigError where the row runs off the body's skin."""
    if params.phantom:
        raise ConfigError("sim://: gap_mm does not apply to a phantom, whose file places its rings")
    reach = [_footprint(k, params) for k in kinds]
    rows = [
        [i for i, k in enumerate(kinds) if k == "ring"],
        [i for i, k in enumerate(kinds) if k != "ring"],
    ]
    widest = [max((reach[i] for i in row), default=0.0) for row in rows]
    out = [np.zeros(2) for _ in kinds]
    for r, row in enumerate(rows):
        y = 0.0
        if r == 1 and rows[0]:
            y = _beside(skin, np.zeros(2), widest[0], widest[1], np.array([0.0, 1.0]), params)[1]
        ends: dict[float, int] = {}  # the outermost object on each side of the row so far
        for n, i in enumerate(row):
            if n == 0:
                out[i] = np.array([0.0, y])
                ends = {1.0: i, -1.0: i}
                continue
            side = 1.0 if n % 2 else -1.0
            last = ends[side]
            out[i] = _beside(skin, out[last], reach[last], reach[i], np.array([side, 0.0]), params)
            ends[side] = i
    for xy, radius in zip(out, reach, strict=True):
        _on_the_skin(xy, radius, params)
    return out


def _beside(
    skin: _Skin, at: np.ndarray, r_at: float, reach: float, way: np.ndarray, params: SimParams
) -> np.ndarray:
    """Where, from the footprint of radius ``r_at`` at ``at`` (body-frame x, y) along ``way``, a
    footprint of radius ``reach`` lies ``params.gap_mm`` from it edge to edge on the skin. Each
    footprint lies in the skin's tangent plane at its centre, so on the body's curve its rim
    stands off the skin and the gap is not the plan's; solved by bisection on the plan distance
    (the edge gap grows with it). Two rims that stand off by different heights (footprints of
    different sizes: 0.6 mm between a sticker and an electrode) come no nearer than that: a
    smaller gap gives the nearest they can lie."""
    lo, hi = 0.5 * (r_at + reach), r_at + reach + params.gap_mm + 20.0
    for _ in range(60):  # 80 mm of bracket to 1e-16 mm: exact to the float
        mid = 0.5 * (lo + hi)
        if _edge_gap(skin, at, r_at, at + mid * way, reach) < params.gap_mm:
            lo = mid
        else:
            hi = mid
    return at + 0.5 * (lo + hi) * way


def _edge_gap(skin: _Skin, a: np.ndarray, ra: float, b: np.ndarray, rb: float) -> float:
    """The gap between two footprints (radii ``ra``, ``rb`` at body-frame points ``a``, ``b``):
    the distance between their rims' points toward each other, each in its own tangent plane
    (on the body's curve they stand off the skin by different heights), negative where the
    footprints overlap."""
    ca, cb = (np.array([*p, float(skin.natural(np.array(p[0]), np.array(p[1])))]) for p in (a, b))
    rims = []
    for c, r, other in ((ca, ra, cb), (cb, rb, ca)):
        n = skin.natural_normal(float(c[0]), float(c[1]))
        d = other - c
        d -= n * float(d @ n)
        rims.append(c + r * d / np.linalg.norm(d))
    apart = rims[1] - rims[0]
    return float(np.copysign(np.linalg.norm(apart), apart @ (cb - ca)))


def _on_the_skin(xy: np.ndarray, reach: float, params: SimParams) -> None:
    """Refuse a layout whose footprint, with the skin's blend around it, leaves the body's skin
    (its mesh, _SKIN_ACROSS and _SKIN_ALONG_MM)."""
    across = abs(float(xy[0])) + reach + _PAD_MM + _BLEND_MM
    along = abs(float(xy[1])) + reach + _PAD_MM + _BLEND_MM
    if across > _SKIN_ACROSS * params.radius_mm or along > _SKIN_ALONG_MM:
        raise ConfigError(
            f"sim://: gap_mm={params.gap_mm:g} lays {params.rings} rings and "
            f"{params.distractors} look-alikes out {across:.0f} mm across a body of radius "
            f"{params.radius_mm:g} mm, past its skin ({_SKIN_ACROSS * params.radius_mm:.0f} mm): "
            "fewer objects, a smaller gap or a larger radius_mm"
        )


def _phantom_slots(path: str) -> tuple[list[np.ndarray], list[str]]:
    """The rings of a phantom file, centred on the view (the plate frame's centroid ahead)."""
    from ringlocd.phantom import load_phantom

    phantom = load_phantom(path)
    if np.any(np.abs(phantom.centres[:, 2]) > 1e-9):
        raise ConfigError(f"phantom {path}: the simulator's plate is flat; every z must be 0")
    xy = phantom.centres[:, :2] - phantom.centres[:, :2].mean(axis=0)
    return list(xy), ["ring"] * len(xy)


def build_scene(params: SimParams) -> Scene:
    """Build the deterministic scene for ``params`` (the same seed gives the same scene)."""
    rng = np.random.default_rng([params.seed, 1])
    skin = _Skin(params.radius_mm, rng, flat=bool(params.phantom))
    rot = _rot_x(params.tilt_deg)
    apex = np.array([0.0, 0.0, params.distance_mm])

    kinds = ["ring"] * params.rings
    kinds += ["sticker" if i % 2 == 0 else "electrode" for i in range(params.distractors)]
    jitter = rng.uniform(-5.0, 5.0, size=(len(_SLOTS), 2))
    spin = rng.uniform(0.0, 2 * np.pi, size=len(_SLOTS))
    slots = [np.array(s, dtype=float) + (jitter[i] if i else 0.0) for i, s in enumerate(_SLOTS)]
    if params.gap_mm >= 0:
        slots = _gap_layout(kinds, params, skin)
    if params.phantom:
        slots, kinds = _phantom_slots(params.phantom)
    body_items = []
    for i, kind in enumerate(kinds):
        x, y = slots[i]
        z = float(skin.natural(np.array(x), np.array(y)))
        n = skin.natural_normal(x, y)
        skin.flats.append((np.array([x, y, z]), n, _footprint(kind, params)))
        body_items.append((kind, np.array([x, y, z]), n, spin[i]))

    def to_cam(p: np.ndarray) -> np.ndarray:
        return p @ rot.T + apex

    placements = []
    for kind, at, n, phi in body_items:
        axis = rot @ n
        ref = np.array([1.0, 0.0, 0.0])
        e1 = ref - axis * (ref @ axis)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(axis, e1)
        c, s = np.cos(phi), np.sin(phi)  # spin each object so no edge lines up with the pixel grid
        e1, e2 = c * e1 + s * e2, -s * e1 + c * e2
        placements.append(Placement(kind, to_cam(at), axis, e1, e2))

    r = params.radius_mm
    xs = np.arange(-_SKIN_ACROSS * r, _SKIN_ACROSS * r + 1e-9, _BODY_STEP_MM)
    ys = np.arange(-_SKIN_ALONG_MM, _SKIN_ALONG_MM + 1e-9, _BODY_STEP_MM)
    gx, gy = np.meshgrid(xs, ys)
    bv, bt = _grid_mesh(xs, ys, skin.height(gx, gy))
    meshes = [Mesh("skin", to_cam(bv), bt)]
    bed = np.array(
        [
            [-3000, -3000, _BED_DEPTH_MM],
            [3000, -3000, _BED_DEPTH_MM],
            [-3000, 3000, _BED_DEPTH_MM],
            [3000, 3000, _BED_DEPTH_MM],
        ],
        dtype=float,
    )
    meshes.append(Mesh("bed", to_cam(bed), np.array([[0, 2, 1], [1, 2, 3]], dtype=np.int32)))
    for p in placements:
        meshes.extend(_object_meshes(p, params))
    rings = [p for p in placements if p.kind == "ring"]
    if params.needle_mm > 0 and rings:
        # Drawn last, so a scene with a needle is otherwise the scene without one.
        meshes.append(_needle(rings[0], params, float(rng.uniform(0.0, 2 * np.pi))))
    return Scene(tuple(meshes), tuple(placements), rot @ np.array([0.0, 0.0, -1.0]))
