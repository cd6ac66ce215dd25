"""Labelled detector images drawn from the simulator, and from recorded takes that carry truth.

A sample is one half-resolution detection image (the size the detector sees, see
``pipeline.detect.detection_image``), its Fourier-enhanced copy, and for every ring in view the
outline of its outer rim projected into the image. The outline, not a box, is kept so that
rotations in the augmentation give tight boxes.

Scenes are drawn from a named stream: ``train`` for the training command, ``validation`` for the
calibration of its score threshold, and ``heldout`` for the detector bench. The streams are
different seeds of one generator, so no held-out scene is ever a training or validation scene
whatever ``--seed`` and ``--images`` say.
"""

from __future__ import annotations

from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ringlocd.drivers.sim.variation import draw, draw_later, draw_layout
from ringlocd.errors import BadRecording
from ringlocd.frames import Intrinsics, Truth
from ringlocd.geometry import RING
from ringlocd.modes import MODES
from ringlocd.pipeline.detect import DETECT_SCALE, detection_image
from ringlocd.pipeline.enhance import enhance

STREAMS = {"train": 1, "heldout": 2, "validation": 3}
NOMINAL_SHARE = 0.25  # scenes rendered with the nominal imaging; the rest draw a variation point
RIM_POINTS = 48  # points per rim circle of the outline (top and bottom rims both go in)
BORDER_PX = 1.0  # a ring whose box comes closer to the image edge than this is "cut", not a target


RECIPE = (
    "Uniform draws: distance 250-700 mm, tilt 0-60 deg, lux 130-750, black surround 60 %, "
    "1-4 rings (1 scene in 10 holds look-alikes only), 0-3 look-alikes (stickers, ECG "
    "electrodes), every quality mode (oneshot carries the projector's speckle), and a camera "
    "shift of up to 70/50/10 mm (x/y/z) that stands for breathing and moves rings about the image. "
    "Imaging: 1 scene in 4 nominal, the others one random point of the simulator's variation "
    "layer (drivers/sim/variation.py draw(): PSF 0.5-2.5 px Gaussian or disc, focus 300-700 mm, "
    "hot spot, vignetting, exposure x0.25-x2, gamma 0.7-1.4, noise x0.5-x3, glaze, fillet, "
    "surround width and reflectance, skin texture, and in oneshot the projector's dots: "
    "sigma 0.5-2 px, one per 12-83 px; draw_later(): the skin's reflectance 0.3-0.7 and in one "
    "scene of two a needle 1.3-2.5 mm across in the first ring's hole). Layout (draw_layout(), "
    "every scene): in one scene of two the objects 0-20 mm apart edge to edge, in rows."
)


@dataclass(frozen=True)
class SceneSpec:
    """What one simulated detector image shows. Lengths in mm, angles in degrees."""

    seed: int
    rings: int
    distractors: int
    distance_mm: float
    tilt_deg: float
    lux: float
    surround: bool
    mode: str
    shift_mm: tuple[float, float, float]  # camera moved off the scene axis (position variety)
    # sim:// variation-layer parameters (name, value): none but the layout's for the nominal
    # renderer
    imaging: tuple[tuple[str, object], ...] = ()


@dataclass(frozen=True)
class Sample:
    """One labelled detection image (uint8, half resolution) and its enhanced copy.

    ``outlines`` is (n, 2 * RIM_POINTS, 2) float32 in detection-image pixels (pixel centres at
    integers), one per ring whose box lies inside the image; ``cut`` counts rings partly outside,
    which training ignores rather than calls background. ``tilts`` are the rings' tilts from the
    line of sight, in degrees (for recall by tilt).
    """

    image: np.ndarray
    enhanced: np.ndarray
    outlines: np.ndarray
    cut: np.ndarray  # (m, 2 * RIM_POINTS, 2): outlines of the rings partly outside the image
    tilts: np.ndarray
    distractor_centres: np.ndarray  # (k, 2) detection-image pixels of the look-alikes in view
    spec: SceneSpec | None = None

    @property
    def boxes(self) -> np.ndarray:
        """(n, 4) x0, y0, x1, y1 of each outline, in detection-image pixel-edge coordinates."""
        return outline_boxes(self.outlines)


def outline_boxes(outlines: np.ndarray) -> np.ndarray:
    """Bounding boxes (x0, y0, x1, y1) of outlines as pixel edges (pixel i spans i-0.5..i+0.5)."""
    if len(outlines) == 0:
        return np.zeros((0, 4), np.float32)
    lo = outlines.min(axis=1) - 0.5
    hi = outlines.max(axis=1) + 0.5
    return np.concatenate([lo, hi], axis=1).astype(np.float32)


def draw_spec(stream: str, seed: int, index: int) -> SceneSpec:
    """The ``index``-th scene of ``stream`` for ``seed``, drawn as RECIPE says."""
    rng = np.random.default_rng([STREAMS[stream], seed, index])
    rings = 0 if rng.random() < 0.1 else int(rng.integers(1, 5))
    # Its own generator, so the geometry draws above stay what they were for a given index.
    irng = np.random.default_rng([STREAMS[stream], seed, index, 1])
    varied = irng.random() >= NOMINAL_SHARE
    imaging: dict[str, object] = {**draw(irng), **draw_later(irng)} if varied else {}
    # The layout is no imaging: drawn for the nominal scenes too, from a generator of its own.
    imaging.update(draw_layout(np.random.default_rng([STREAMS[stream], seed, index, 2])))
    return SceneSpec(
        seed=int(rng.integers(0, 2**31 - 1)),
        rings=rings,
        distractors=int(rng.integers(0, 4)) if rings else int(rng.integers(1, 4)),
        distance_mm=float(rng.uniform(250.0, 700.0)),
        tilt_deg=float(rng.uniform(0.0, 60.0)),
        lux=float(rng.uniform(130.0, 750.0)),
        surround=bool(rng.random() < 0.6),
        mode=str(rng.choice(sorted(MODES))),
        shift_mm=(
            float(rng.uniform(-70.0, 70.0)),
            float(rng.uniform(-50.0, 50.0)),
            float(rng.uniform(-10.0, 10.0)),
        ),
        imaging=tuple(sorted(imaging.items())),
    )


def rim_outline(
    centre: np.ndarray, axis: np.ndarray, intr: Intrinsics, origin: np.ndarray
) -> tuple[np.ndarray, float]:
    """The outer rims (skin side and top) of a ring projected to full-resolution pixels.

    Returns the (2 * RIM_POINTS, 2) pixels and the ring's tilt from the line of sight in degrees.
    ``origin`` is where the camera sits in the scene's frame.
    """
    axis = axis / np.linalg.norm(axis)
    ref = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(axis, ref)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    t = np.linspace(0.0, 2 * np.pi, RIM_POINTS, endpoint=False)
    circle = RING.outer_radius_mm * (np.cos(t)[:, None] * e1 + np.sin(t)[:, None] * e2)
    rims = np.concatenate([circle, circle + RING.height_mm * axis]) + centre - origin
    uv = intr.project(rims)
    sight = (centre - origin) / np.linalg.norm(centre - origin)
    tilt = float(np.degrees(np.arccos(np.clip(-sight @ axis, -1.0, 1.0))))
    return uv, tilt


def _to_detection_px(uv: np.ndarray) -> np.ndarray:
    """Full-resolution pixel coordinates to detection-image ones (area downscaling by 2)."""
    return (uv + 0.5) / DETECT_SCALE - 0.5


def label(
    truth: Truth, intr: Intrinsics, origin: np.ndarray, shape: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Outlines in view, outlines cut by the border, tilts and look-alike centres (detection px)."""
    inside, cut, tilts = [], [], []
    h, w = shape
    for m in truth.markers:
        uv, tilt = rim_outline(np.array(m.entry_point_mm), np.array(m.normal), intr, origin)
        pts = _to_detection_px(uv)
        x0, y0 = pts.min(axis=0) - 0.5
        x1, y1 = pts.max(axis=0) + 0.5
        if x1 < 0 or y1 < 0 or x0 > w or y0 > h:
            continue  # entirely out of view
        if x0 < BORDER_PX or y0 < BORDER_PX or x1 > w - BORDER_PX or y1 > h - BORDER_PX:
            cut.append(pts)
        else:
            inside.append(pts)
            tilts.append(tilt)
    looks = []
    for d in truth.distractors:
        c = _to_detection_px(intr.project(np.array(d.centre_mm) - origin))[0]
        if 0 <= c[0] < w and 0 <= c[1] < h:
            looks.append(c)

    def stack(items: list[np.ndarray]) -> np.ndarray:
        n = 2 * RIM_POINTS
        return np.array(items, np.float32).reshape(len(items), n, 2)

    return (
        stack(inside),
        stack(cut),
        np.array(tilts, np.float32),
        np.array(looks, np.float32).reshape(-1, 2),
    )


def render(spec: SceneSpec) -> Sample:
    """Render ``spec`` with the simulator and label it (about 0.3 s at 1280x800)."""
    from ringlocd.drivers.sim.params import SimParams
    from ringlocd.drivers.sim.render import INTRINSICS, Renderer
    from ringlocd.drivers.sim.scene import build_scene
    from ringlocd.drivers.sim.variation import imaging_of

    params = SimParams(
        seed=spec.seed,
        rings=spec.rings,
        distractors=spec.distractors,
        distance_mm=spec.distance_mm,
        tilt_deg=spec.tilt_deg,
        lux=spec.lux,
        surround=spec.surround,
        **dict(spec.imaging),  # type: ignore[arg-type]
    )
    scene = build_scene(params)
    renderer = Renderer(
        scene, INTRINSICS, imaging_of(params), distance_mm=spec.distance_mm, seed=spec.seed
    )
    origin = np.array(spec.shift_mm)
    rng = np.random.default_rng([spec.seed, 3])
    gray = renderer.gray(renderer.hits(origin), origin, MODES[spec.mode], spec.lux, rng)
    small = detection_image(gray)
    outlines, cut, tilts, looks = label(scene.truth(), INTRINSICS, origin, small.shape)
    return Sample(small, enhance(small, scale=DETECT_SCALE), outlines, cut, tilts, looks, spec)


def simulated(
    stream: str, seed: int, count: int, workers: int = 2, start: int = 0
) -> Iterator[Sample]:
    """``count`` rendered samples of ``stream``, in index order whatever ``workers`` is."""
    specs = [draw_spec(stream, seed, start + i) for i in range(count)]
    if workers <= 1:
        yield from map(render, specs)
        return
    with ProcessPoolExecutor(workers) as pool:
        yield from pool.map(render, specs, chunksize=4)


def from_take(root: str | Path) -> Iterator[Sample]:
    """Labelled samples from a recorded take's gray frames; the take must carry truth (sim).

    This is how hard cases (``ringlocd record --keep-hard``) go back into training.
    """
    from ringlocd.recording import TRUTH_JSONL, Take

    take = Take(root)
    if not take.truth:
        raise BadRecording(
            take.root / TRUTH_JSONL,
            "no ground truth: only takes recorded from sim:// can be used as training data",
        )
    for i in range(len(take)):
        frame = take.gray(i)
        if frame.truth is None:
            raise BadRecording(take.root / TRUTH_JSONL, f"no truth for frame {frame.seq}")
        small = detection_image(frame.image)
        outlines, cut, tilts, looks = label(frame.truth, take.intrinsics, np.zeros(3), small.shape)
        yield Sample(small, enhance(small, scale=DETECT_SCALE), outlines, cut, tilts, looks)
