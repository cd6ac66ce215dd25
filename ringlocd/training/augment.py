"""Training crops with the paper's augmentations (section 2.2.3), for gray images.

Each crop is a random affine view of a sample (scale 0.5-1.5, rotation up to 10 degrees,
horizontal flip with probability 0.5) with brightness jitter 0.4, or, half the time, a mosaic of
four such views. Crops are smaller than the image, so where a crop sits stands for the paper's
translation: near a ring or a look-alike, or anywhere within 0.4 of the image from its centre.
Ring outlines go through the same transform, so boxes stay tight; rings that a crop or mosaic
tile cuts are marked "ignore" rather than background. numpy and OpenCV only; every draw comes
from the generator passed in.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ringlocd.training.scenes import BORDER_PX, Sample, outline_boxes

SCALE = (0.5, 1.5)
ROTATE_DEG = 10.0
TRANSLATE = 0.1  # crop centres away from rings move within 4x this of the image
FLIP = 0.5
BRIGHTNESS = 0.4
MOSAIC = 0.5
AUGMENTATION = (
    f"flip {FLIP}, mosaic {MOSAIC}, brightness {BRIGHTNESS}, rotation {ROTATE_DEG:g} deg, "
    f"scale {SCALE[0]}-{SCALE[1]}, translation by crop placement (within {4 * TRANSLATE:g} of "
    "the image, or near a ring or look-alike); original and Fourier-enhanced copy of every image"
)
AIM_AT_RING = 0.6  # most crops are centred near a ring, so small crops still see rings
AIM_AT_LOOKALIKE = 0.25  # and many near a sticker or electrode: the hard negatives


@dataclass(frozen=True)
class Crop:
    """A training crop: the image, tight boxes of the rings wholly inside (x0, y0, x1, y1) and
    boxes of rings that are cut, to be ignored."""

    image: np.ndarray  # uint8 (size, size)
    boxes: np.ndarray  # (n, 4) float32
    ignore: np.ndarray  # (m, 4) float32
    lookalikes: np.ndarray  # (k, 2) float32: centres of stickers and electrodes in the crop


def _affine(sample: Sample, size: int, rng: np.random.Generator) -> np.ndarray:
    """A 2x3 matrix from sample pixels to crop pixels."""
    h, w = sample.image.shape
    s = rng.uniform(*SCALE)
    a = np.deg2rad(rng.uniform(-ROTATE_DEG, ROTATE_DEG))
    aim = rng.random()
    looks = sample.distractor_centres
    if len(sample.outlines) and aim < AIM_AT_RING:
        centre = sample.outlines[rng.integers(len(sample.outlines))].mean(axis=0)
        centre = centre + rng.uniform(-0.3, 0.3, 2) * size / s
    elif len(looks) and aim < AIM_AT_RING + AIM_AT_LOOKALIKE:
        centre = looks[rng.integers(len(looks))] + rng.uniform(-0.3, 0.3, 2) * size / s
    else:
        centre = np.array([w / 2, h / 2]) + rng.uniform(-TRANSLATE, TRANSLATE, 2) * [w, h] * 4
    flip = -1.0 if rng.random() < FLIP else 1.0
    rot = s * np.array([[np.cos(a) * flip, -np.sin(a)], [np.sin(a) * flip, np.cos(a)]])
    t = np.array([size / 2, size / 2]) - rot @ centre
    return np.column_stack([rot, t])


def _warp_points(outlines: np.ndarray, m: np.ndarray) -> np.ndarray:
    return outlines @ m[:, :2].T + m[:, 2] if len(outlines) else outlines


def _split(
    outlines: np.ndarray, region: tuple[float, float, float, float]
) -> tuple[np.ndarray, np.ndarray]:
    """Boxes of ``outlines`` wholly inside ``region`` (x0, y0, x1, y1), and the ones it cuts."""
    boxes = outline_boxes(outlines)
    if not len(boxes):
        return boxes, boxes
    x0, y0, x1, y1 = region
    b = BORDER_PX
    inside = (boxes[:, 0] >= x0 + b) & (boxes[:, 1] >= y0 + b)
    inside &= (boxes[:, 2] <= x1 - b) & (boxes[:, 3] <= y1 - b)
    touching = (boxes[:, 2] > x0) & (boxes[:, 3] > y0) & (boxes[:, 0] < x1) & (boxes[:, 1] < y1)
    return boxes[inside], boxes[touching & ~inside]


def _view(
    sample: Sample, image: np.ndarray, size: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One affine view: the warped image, the ring and cut-ring outlines, and the look-alike
    centres, in crop pixels."""
    m = _affine(sample, size, rng)
    warped = cv2.warpAffine(
        image, m, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101
    )
    gain = 1.0 + rng.uniform(-BRIGHTNESS, BRIGHTNESS)
    warped = np.clip(warped.astype(np.float32) * gain, 0, 255).astype(np.uint8)
    looks = _warp_points(sample.distractor_centres, m)
    return warped, _warp_points(sample.outlines, m), _warp_points(sample.cut, m), looks


def make_crop(
    samples: list[Sample], enhanced: list[bool], size: int, rng: np.random.Generator
) -> Crop:
    """One crop from ``samples[0]`` or, half the time, a mosaic of four (``samples`` has four).

    ``enhanced[i]`` says whether sample i is seen through its Fourier-enhanced copy. Where a crop
    reaches past the image, the border is reflected; a ring mirrored there has no label and
    counts as background (a known flaw, noted in the README: the next training round should
    ignore what lies outside the image).
    """
    pick = [s.enhanced if e else s.image for s, e in zip(samples, enhanced, strict=True)]
    if rng.random() >= MOSAIC:
        img, rings, cut, looks = _view(samples[0], pick[0], size, rng)
        whole = (0, 0, size, size)
        boxes, ignore = _split(rings, whole)
        ignore = np.concatenate([ignore, _clip_to(outline_boxes(cut), whole)])
        return Crop(img, boxes, ignore, _points_in(looks, whole))
    cx, cy = (int(v) for v in rng.integers(size // 4, 3 * size // 4, 2))
    regions = [(0, 0, cx, cy), (cx, 0, size, cy), (0, cy, cx, size), (cx, cy, size, size)]
    out = np.zeros((size, size), np.uint8)
    boxes_all, ignore_all, looks_all = [], [], []
    for k, (x0, y0, x1, y1) in enumerate(regions):
        img, rings, cut, looks = _view(samples[k], pick[k], size, rng)
        looks_all.append(_points_in(looks, (x0, y0, x1, y1)))
        out[y0:y1, x0:x1] = img[y0:y1, x0:x1]
        boxes, ignore = _split(rings, (x0, y0, x1, y1))
        boxes_all.append(boxes)
        ignore_all += [_clip_to(ignore, (x0, y0, x1, y1))]
        ignore_all += [_clip_to(outline_boxes(cut), (x0, y0, x1, y1))]
    return Crop(
        out, np.concatenate(boxes_all), np.concatenate(ignore_all), np.concatenate(looks_all)
    )


def _points_in(points: np.ndarray, region: tuple[float, float, float, float]) -> np.ndarray:
    x0, y0, x1, y1 = region
    if not len(points):
        return np.zeros((0, 2), np.float32)
    keep = (points[:, 0] >= x0) & (points[:, 0] < x1) & (points[:, 1] >= y0) & (points[:, 1] < y1)
    return points[keep].astype(np.float32)


def _clip_to(boxes: np.ndarray, region: tuple[float, float, float, float]) -> np.ndarray:
    """Boxes clipped to a region (the crop or a mosaic tile), dropping the ones that miss it."""
    if not len(boxes):
        return boxes
    x0, y0, x1, y1 = region
    c = boxes.copy()
    c[:, [0, 2]] = np.clip(c[:, [0, 2]], x0, x1)
    c[:, [1, 3]] = np.clip(c[:, [1, 3]], y0, y1)
    return c[(c[:, 2] > c[:, 0]) & (c[:, 3] > c[:, 1])]
