"""Stage 2, detect: ring proposals on the original and the enhanced image, fused by NMS.

Any detector implements :class:`Detector` (one image in, boxes out), so the learned single-stage
detector plugs in beside the classical one. The classical detector follows the paper's traditional
chain (section 2.1): histogram equalisation and Gaussian blur, an opening, a threshold, connected
components, area screening and circularity. It is deliberately permissive about look-alikes:
stickers and electrodes must reach the 3D gates and be rejected there, by their geometry.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from ringlocd.pipeline.enhance import enhance
from ringlocd.pipeline.types import DEFAULT_DETECTOR, DETECTORS, Box, Detection


class Detector(Protocol):
    """Proposes ring boxes on one 8-bit gray image."""

    name: str

    def detect(self, image: np.ndarray, source: str) -> list[Detection]:
        """Boxes on ``image`` (uint8 HxW); ``source`` labels them ("original" or "enhanced")."""
        ...


@dataclass(frozen=True)
class ClassicalParams:
    """Thresholds of the classical detector, in pixels of the detection image (half resolution:
    a ring at 400 mm is about 26 px across). Areas are of the white blob with its hole.
    """

    blur_px: int = 3
    open_px: int = 3
    block_px: int = 75  # adaptive-threshold window: wider than the largest ring we expect
    offset: float = 12.0  # how much brighter than the local mean a ring pixel is
    enhanced_level: int = 150  # threshold on the enhanced image (128 = no band-pass response)
    min_area_px: int = 40
    max_area_px: int = 10000
    min_circularity: float = 0.55  # 4 pi A / P^2 of the filled outer contour
    min_axis_ratio: float = 0.35  # minor/major of the fitted ellipse: tilt up to about 70 degrees


class ClassicalDetector:
    """The paper's thresholding chain as a :class:`Detector`."""

    name = "classical"

    def __init__(self, params: ClassicalParams | None = None) -> None:
        self.p = params or ClassicalParams()

    def _binary(self, image: np.ndarray, source: str) -> np.ndarray:
        p = self.p
        if source == "enhanced":
            blurred = cv2.GaussianBlur(image, (p.blur_px, p.blur_px), 0)
            _, binary = cv2.threshold(blurred, p.enhanced_level, 255, cv2.THRESH_BINARY)
        else:
            eq = cv2.equalizeHist(image)
            blurred = cv2.GaussianBlur(eq, (p.blur_px, p.blur_px), 0)
            binary = cv2.adaptiveThreshold(
                blurred, 255, cv2.ADAPTIVE_THRESH_MEAN_C, cv2.THRESH_BINARY, p.block_px, -p.offset
            )
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (p.open_px, p.open_px))
        return cv2.morphologyEx(binary, cv2.MORPH_OPEN, kernel)

    def detect(self, image: np.ndarray, source: str) -> list[Detection]:
        p = self.p
        binary = self._binary(image, source)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
        out: list[Detection] = []
        for k in range(1, n):
            x, y, w, h, area = (int(v) for v in stats[k])
            if not p.min_area_px <= area <= p.max_area_px or min(w, h) < 4:
                continue
            blob = (labels[y : y + h, x : x + w] == k).astype(np.uint8)
            contours, _ = cv2.findContours(blob, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            outer = max(contours, key=cv2.contourArea)
            if len(outer) < 5:
                continue
            filled = cv2.contourArea(outer)
            perimeter = cv2.arcLength(outer, True)
            circularity = 4 * np.pi * filled / max(perimeter * perimeter, 1e-9)
            (_, _), (a1, a2), _ = cv2.fitEllipse(outer)
            ratio = min(a1, a2) / max(a1, a2, 1e-9)
            if circularity < p.min_circularity or ratio < p.min_axis_ratio:
                continue
            score = float(min(1.0, circularity) * (0.5 + 0.5 * ratio))
            out.append(Detection((x, y, w, h), score, source))
        return out


def iou(a: Box, b: Box) -> float:
    """Intersection over union of two boxes."""
    ax, ay, aw, ah = a
    bx, by, bw, bh = b
    iw = max(0, min(ax + aw, bx + bw) - max(ax, bx))
    ih = max(0, min(ay + ah, by + bh) - max(ay, by))
    inter = iw * ih
    union = aw * ah + bw * bh - inter
    return inter / union if union > 0 else 0.0


def overlap_of_smaller(a: Box, b: Box) -> float:
    """Intersection over the smaller box's area: 1 when one box lies inside the other."""
    ax, ay, aw, ah = a
    bx, by, bw, bh = b
    iw = max(0, min(ax + aw, bx + bw) - max(ax, bx))
    ih = max(0, min(ay + ah, by + bh) - max(ay, by))
    smaller = min(aw * ah, bw * bh)
    return iw * ih / smaller if smaller > 0 else 0.0


def _same_object(a: Box, b: Box, threshold: float) -> bool:
    return iou(a, b) > threshold or overlap_of_smaller(a, b) > 0.6


def nms(detections: list[Detection], threshold: float = 0.3) -> list[Detection]:
    """Greedy non-maximum suppression, deterministic: ties break by box position.

    Nested boxes count as one object and the inner one is kept: on the enhanced image the bright
    skin around a black surround forms a second, larger ring around the real one.
    """
    order = sorted(detections, key=lambda d: (-d.score, d.box))
    keep: list[Detection] = []
    for d in order:
        clash = [k for k in keep if _same_object(d.box, k.box, threshold)]
        if not clash:
            keep.append(d)
            continue
        for k in clash:
            nested = overlap_of_smaller(d.box, k.box) > 0.9
            if nested and d.box[2] * d.box[3] < 0.5 * k.box[2] * k.box[3]:
                keep[keep.index(k)] = d  # the inner box replaces the halo around it
                break
    unique = {d.box: d for d in keep}
    return sorted(unique.values(), key=lambda d: (d.box[1], d.box[0]))


# Detection runs on the image downscaled by this factor: proposals only need to find the ring,
# the later stages measure it at full resolution. It quarters the cost of enhance and detect.
DETECT_SCALE = 2


def detection_image(gray: np.ndarray) -> np.ndarray:
    """The full-resolution gray image downscaled by DETECT_SCALE (area averaging)."""
    h, w = gray.shape
    return cv2.resize(gray, (w // DETECT_SCALE, h // DETECT_SCALE), interpolation=cv2.INTER_AREA)


def to_full_resolution(detections: list[Detection]) -> list[Detection]:
    """Boxes from the detection image back in full-resolution pixels."""
    s = DETECT_SCALE
    return [
        Detection((d.box[0] * s, d.box[1] * s, d.box[2] * s, d.box[3] * s), d.score, d.source)
        for d in detections
    ]


def make_detector(name: str = DEFAULT_DETECTOR, model: str | Path | None = None) -> Detector:
    """The detector called ``name``: ``onnx`` (the shipped model, or ``model``) or ``classical``.

    Raises ModelError, naming the file, when the ONNX model is missing or cannot be loaded.
    """
    if name == "classical":
        return ClassicalDetector()
    if name == "onnx":
        from ringlocd.pipeline.learned import OnnxDetector

        return OnnxDetector(model)
    raise ValueError(f"unknown detector {name!r}; expected one of {', '.join(DETECTORS)}")


def proposals(detector: Detector, gray: np.ndarray) -> list[Detection]:
    """The fused proposals of one full-resolution gray image, in full-resolution pixels, as
    ``locate_frame`` makes them (which runs the two images side by side instead)."""
    small = detection_image(gray)
    found = detector.detect(small, "original")
    found += detector.detect(enhance(small, scale=DETECT_SCALE), "enhanced")
    return to_full_resolution(nms(found))
