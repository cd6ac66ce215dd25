"""The pipeline for one gray/depth pair: enhance, detect, mask, then per ROI refine or baseline.

``locate_pair`` is the one entry point for a frame pair: it takes everything it needs (the mode, and
so whether the gray image carries speckle) from the frames themselves, so no caller re-derives it.
``locate_frame`` is the array-level function under it. Both are pure functions of their inputs
(the timer only measures, it never changes a result), so the same frame always gives the same
output bits. Given an executor it runs the enhanced-image branch beside the original one and the
rings side by side; results are gathered in a fixed order, so threads change the timings only.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import Executor, Future
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from ringlocd.errors import BadFrame, ConfigError
from ringlocd.frames import DepthFrame, GrayFrame, Intrinsics
from ringlocd.modes import DisparityGrid, get_mode
from ringlocd.pipeline.detect import (
    DETECT_SCALE,
    Detector,
    detection_image,
    make_detector,
    nms,
    to_full_resolution,
)
from ringlocd.pipeline.enhance import enhance
from ringlocd.pipeline.gate import GateLimits
from ringlocd.pipeline.mask import Blob, analyse_blob, label_mask, masked_depth, touches_border
from ringlocd.pipeline.motion import context, roi_shift
from ringlocd.pipeline.pair import PairCrops, crops
from ringlocd.pipeline.refine import refine_ring
from ringlocd.pipeline.traditional import locate_traditional
from ringlocd.pipeline.types import Box, Detection, FrameResult, Rejection, RingPose

METHODS = ("refined", "traditional")
STAGES = ("enhance", "detect", "mask", "cloud", "fit", "register", "gate")


@dataclass(frozen=True)
class PipelineConfig:
    """How to locate: the method, the detector, and the gate limits."""

    method: str = "refined"
    detector: Detector = field(default_factory=make_detector)
    limits: GateLimits = field(default_factory=GateLimits)


T = TypeVar("T")


class _Laps:
    """Adds the time since the previous lap to a stage's total."""

    def __init__(self, clock: Callable[[], float]) -> None:
        self.clock = clock
        self.totals = dict.fromkeys(STAGES, 0.0)
        self.start = self.last = clock()

    def __call__(self, stage: str) -> None:
        now = self.clock()
        self.totals[stage] += now - self.last
        self.last = now

    def add(self, other: _Laps) -> None:
        for k, v in other.totals.items():
            self.totals[k] += v

    def ms(self) -> dict[str, float]:
        """Per-stage work (summed over rings, which may overlap in time) and total wall time."""
        out = {k: round(v * 1e3, 3) for k, v in self.totals.items()}
        out["total"] = round((self.clock() - self.start) * 1e3, 3)
        return out


class _Inline:
    """A stand-in for an executor that runs each call at once, in the caller's thread."""

    def submit(self, fn: Callable[..., T], *args: Any) -> Future[T]:
        f: Future[T] = Future()
        f.set_result(fn(*args))
        return f


def check_inputs(
    gray: np.ndarray, depth: np.ndarray, intr: Intrinsics, gray_name: str = "gray"
) -> None:
    """Raise BadFrame unless gray is uint8 HxW and depth uint16 HxW on the intrinsics' grid."""
    for name, img, dtype in ((gray_name, gray, np.uint8), ("depth", depth, np.uint16)):
        if not isinstance(img, np.ndarray) or img.dtype != dtype or img.shape != intr.shape:
            got = f"{img.dtype} {img.shape}" if isinstance(img, np.ndarray) else type(img).__name__
            raise BadFrame(f"{name} is {got}, expected {np.dtype(dtype)} {intr.shape}")


def check_pair(pair: tuple[np.ndarray, np.ndarray], intr: Intrinsics) -> None:
    """Raise BadFrame unless the IR pair is two real-valued HxW images on the intrinsics' grid."""
    if not isinstance(pair, tuple) or len(pair) != 2:
        raise BadFrame(f"IR pair is {type(pair).__name__}, expected (left, right) images")
    for name, img in zip(("IR pair left", "IR pair right"), pair, strict=True):
        ok = isinstance(img, np.ndarray) and img.shape == intr.shape and img.dtype.kind in "uf"
        if not ok:
            got = f"{img.dtype} {img.shape}" if isinstance(img, np.ndarray) else type(img).__name__
            raise BadFrame(f"{name} is {got}, expected a float or uint image {intr.shape}")


def _dedupe(poses: list[RingPose], limit_mm: float) -> tuple[list[RingPose], list[Rejection]]:
    """Keep one pose per ring when two ROIs landed on the same one."""
    kept: list[RingPose] = []
    dropped: list[Rejection] = []
    for p in poses:
        if any(
            np.linalg.norm(np.subtract(p.entry_point_mm, k.entry_point_mm)) < limit_mm for k in kept
        ):
            dropped.append(Rejection("duplicate of another detection", p.roi))
        else:
            kept.append(p)
    return kept, dropped


def _enhanced_branch(
    detector: Detector, small: np.ndarray, clock: Callable[[], float]
) -> tuple[list[Any], _Laps]:
    laps = _Laps(clock)
    enhanced = enhance(small, scale=DETECT_SCALE)
    laps("enhance")
    found = detector.detect(enhanced, "enhanced")
    laps("detect")
    return found, laps


@dataclass(frozen=True)
class _RoiTask:
    """Everything one ROI's refinement reads, and nothing else: its blob, its masked depth
    (pixels u, v with depth z in mm), and the gray images' window around it. Small and picklable,
    so the rings can run in worker processes as well as threads (``locate_frame``)."""

    blob: Blob
    u: np.ndarray
    v: np.ndarray
    z: np.ndarray
    window: Box  # motion.context: the ROI with a margin, which is all the refinement reads
    gray: np.ndarray  # the gray image inside ``window``
    after: np.ndarray | None  # the after-gray image inside ``window``, if any
    shape: tuple[int, int]  # the full image's
    intr: Intrinsics
    limits: GateLimits
    speckle: bool
    grid: DisparityGrid | None
    pair: PairCrops | None  # the IR pair's windows around the ring, where the frame has a pair


def _roi_task(
    k: int,
    blob: Blob,
    gray: np.ndarray,
    depth: np.ndarray,
    mask: np.ndarray,
    intr: Intrinsics,
    cfg: PipelineConfig,
    speckle: bool,
    after: np.ndarray | None,
    grid: DisparityGrid | None,
    pair: tuple[np.ndarray, np.ndarray] | None,
) -> _RoiTask:
    """ROI ``k``'s task: its masked depth and its window of the gray images (and of the IR
    pair)."""
    u, v, z = masked_depth(depth, mask, k + 1, blob.roi, intr.mm_per_unit())
    window = context(blob.roi, gray.shape)
    x, y, w, h = window
    cut = (slice(y, y + h), slice(x, x + w))
    return _RoiTask(
        blob,
        u.astype(float),
        v.astype(float),
        z,
        window,
        gray[cut].copy(),
        after[cut].copy() if after is not None else None,
        gray.shape,
        intr,
        cfg.limits,
        speckle,
        grid,
        crops(pair, window, z, intr) if pair is not None else None,
    )


def _canvas(task: _RoiTask, image: np.ndarray) -> np.ndarray:
    """A full-size image holding ``image`` at the task's window (zero elsewhere, where the
    refinement never reads), so the ROI keeps its full-image coordinates."""
    out = np.zeros(task.shape, np.uint8)
    x, y, w, h = task.window
    out[y : y + h, x : x + w] = image
    return out


def _one_roi(task: _RoiTask, clock: Callable[[], float]) -> tuple[RingPose | Rejection, _Laps]:
    """Refine one ROI (module-level and fed a picklable task: it may run in another process)."""
    laps = _Laps(clock)
    blob = task.blob
    gray = _canvas(task, task.gray)
    after = _canvas(task, task.after) if task.after is not None else None
    laps("mask")
    try:
        motion = roi_shift(gray, after, blob.roi) if after is not None else (0.0, 0.0)
        laps("fit")
        result = refine_ring(
            gray,
            blob,
            task.u,
            task.v,
            task.z,
            task.intr,
            task.speckle,
            task.limits,
            laps,
            motion,
            task.grid,
            task.pair,
        )
    except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
        # A numerical failure on one ROI (degenerate points, a singular fit) is that ROI's
        # rejection; it must not take the other rings of the frame down with it.
        result = Rejection(f"numerical failure: {exc}", blob.roi)
    return result, laps


def _traditional(
    blob: Blob, depth: np.ndarray, intr: Intrinsics, clock: Callable[[], float]
) -> tuple[RingPose | Rejection, _Laps]:
    """The paper's traditional method on one ROI (the baseline; it runs in the caller)."""
    laps = _Laps(clock)
    result = locate_traditional(blob, depth, intr)
    laps("fit")
    return result, laps


def _detections(
    gray: np.ndarray, detector: Detector, pool: Executor | _Inline, laps: _Laps
) -> list[Detection]:
    """Proposals from the original and the enhanced image (full-resolution boxes, after NMS)."""
    small = detection_image(gray)
    laps("enhance")  # the downscale prepares both images
    branch = pool.submit(_enhanced_branch, detector, small, laps.clock)
    # Inline, the branch has just run and timed itself; threaded, it runs beside what follows.
    # Either way the original image's detection is timed from here, so nothing counts twice.
    laps.last = laps.clock()
    original = detector.detect(small, "original")
    laps("detect")
    enhanced, branch_laps = branch.result()
    laps.add(branch_laps)
    laps.last = laps.clock()
    return to_full_resolution(nms(original + enhanced))


def _blobs(
    gray: np.ndarray, detections: list[Detection], speckle: bool, method: str
) -> tuple[list[Blob], list[Rejection]]:
    """Each proposal's blob, or the reason it has none the pipeline can use."""
    rejected: list[Rejection] = []
    blobs = []
    for det in detections:
        blob = analyse_blob(gray, det, speckle)
        if isinstance(blob, str):
            rejected.append(Rejection(blob, det.box))
        elif touches_border(blob.roi, gray.shape) and method == "refined":
            rejected.append(Rejection("ROI touches the image border", blob.roi))
        else:
            blobs.append(blob)
    return blobs, rejected


def locate_frame(
    gray: np.ndarray,
    depth: np.ndarray,
    intr: Intrinsics,
    config: PipelineConfig | None = None,
    *,
    speckle: bool = False,
    clock: Callable[[], float] = time.perf_counter,
    executor: Executor | None = None,
    ring_executor: Executor | None = None,
    after: np.ndarray | None = None,
    disparity_grid: DisparityGrid | None = None,
    pair: tuple[np.ndarray, np.ndarray] | None = None,
) -> FrameResult:
    """Locate every ring in one registered gray/depth pair.

    ``speckle`` says the gray image carries the projector's dots (oneshot). ``after`` is the gray
    image taken after the depth step, if any: rings that moved while depth was taken are placed
    half-way and carry the rest as uncertainty (motion.py). ``disparity_grid`` says which depths
    the camera's matcher can deliver in this frame's mode (QualityMode.disparity_grid; None where
    not known), so each pose states the steps of one frame's depth. ``pair`` is the IR pair the
    depth was matched from, if the source delivers it (DepthFrame.pair): each ring's top plane is
    then measured on it (pair.py). Raises BadFrame for
    arrays that break the frame contract; everything else (no depth, a ring at the border, a
    distractor) becomes a rejection with its reason.

    ``executor`` runs the enhanced image's detection beside the original's, and the rings side by
    side unless ``ring_executor`` is given. The rings' work is many small numpy calls that hold
    the GIL, so threads barely overlap it; worker processes do (``workers.ring_processes``: each
    ring is sent only what it reads, ``_RoiTask``). Either way the results are the same bits.
    """
    cfg = config or PipelineConfig()
    if cfg.method not in METHODS:
        raise ValueError(f"unknown method {cfg.method!r}; expected one of {', '.join(METHODS)}")
    check_inputs(gray, depth, intr)
    if after is not None:
        check_inputs(after, depth, intr, gray_name="after-gray")
    if pair is not None:
        check_pair(pair, intr)
    pool: Executor | _Inline = executor or _Inline()
    laps = _Laps(clock)
    detections = _detections(gray, cfg.detector, pool, laps)
    blobs, rejected = _blobs(gray, detections, speckle, cfg.method)
    mask = label_mask(gray.shape, blobs)
    laps("mask")
    if cfg.method == "traditional":
        results = [_traditional(b, depth, intr, clock) for b in blobs]
    else:
        tasks = [
            _roi_task(k, b, gray, depth, mask, intr, cfg, speckle, after, disparity_grid, pair)
            for k, b in enumerate(blobs)
        ]
        laps("mask")
        rings = ring_executor or pool
        # The caller refines the last ring itself while the pool has the others: it would
        # only wait otherwise, and a lone ring then costs no hand-over at all.
        futures = [rings.submit(_one_roi, t, clock) for t in tasks[:-1]]
        last = [_one_roi(t, clock) for t in tasks[-1:]]
        results = [f.result() for f in futures] + last
    poses: list[RingPose] = []
    for result, roi_laps in results:
        laps.add(roi_laps)
        if isinstance(result, RingPose):
            poses.append(result)
        else:
            rejected.append(result)
    laps.last = clock()
    poses, dupes = _dedupe(poses, cfg.limits.duplicate_mm)
    laps("gate")
    return FrameResult(tuple(poses), tuple(rejected + dupes), laps.ms(), tuple(detections))


def locate_pair(
    gray: GrayFrame,
    depth: DepthFrame,
    intr: Intrinsics,
    config: PipelineConfig | None = None,
    *,
    clock: Callable[[], float] = time.perf_counter,
    executor: Executor | None = None,
    ring_executor: Executor | None = None,
) -> FrameResult:
    """Locate every ring in one gray/depth pair, reading the mode from the frames themselves.

    A replayed take delivers what was recorded whatever mode was asked for, so the frame's own
    mode (not the one requested) says whether the gray image carries the projector's speckle,
    and, with the camera's baseline, which depths its matcher can deliver. Raises BadFrame when
    the two frames disagree on their mode or the mode is unknown.
    """
    if gray.mode != depth.mode:
        raise BadFrame(
            f"gray frame {gray.seq} is {gray.mode!r} but depth frame {depth.seq} is {depth.mode!r}"
        )
    try:
        mode = get_mode(gray.mode)
    except ConfigError as exc:
        raise BadFrame(f"frame {gray.seq}: {exc}") from None
    after = depth.after.image if depth.after is not None else None
    return locate_frame(
        gray.image,
        depth.depth,
        intr,
        config,
        speckle=mode.oneshot,
        clock=clock,
        executor=executor,
        ring_executor=ring_executor,
        after=after,
        disparity_grid=mode.disparity_grid(intr.fx, intr.baseline_mm),
        pair=depth.pair,
    )
