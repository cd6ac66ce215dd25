"""The detector alone, on simulated images: what ``ringlocd bench detector`` reports, what the
training command calibrates its threshold with and writes into the model card.

It lives in the training package (numpy and onnxruntime, no torch) so that training never imports
a bench; ``ringlocd.bench.detector`` wraps it with files and a plot.

The images come from the ``heldout`` stream of ``training.scenes`` (seeds the training command
never draws). Each image goes through the detector as the pipeline runs it: on the detection
image and its Fourier-enhanced copy, the two fused by the pipeline's NMS. A detection is a ring
when its box centre lies within half the true box's smaller side of the true centre; a
detection on a ring cut by the image border is neither right nor wrong; every other detection is
a false positive, and counts as "on a look-alike" when it lies on a sticker or an electrode.
Centre errors are in full-resolution pixels.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ringlocd.pipeline.detect import DETECT_SCALE, ClassicalDetector, Detector, nms
from ringlocd.pipeline.learned import OnnxDetector
from ringlocd.pipeline.types import Detection
from ringlocd.progress import Progress
from ringlocd.training import scenes
from ringlocd.training.scenes import outline_boxes

TILT_BANDS = ((0.0, 45.0), (45.0, 60.0), (60.0, 90.0))
LOOKALIKE_PX = 12.0  # a false positive this close (detection px) to a look-alike is "on" it


def _centre(box: np.ndarray) -> np.ndarray:
    return np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2])


def _det_box(d: Detection) -> np.ndarray:
    """An integer box (pixels x..x+w-1) in the labels' pixel-centre coordinates."""
    x, y, w, h = d.box
    return np.array([x - 0.5, y - 0.5, x + w - 0.5, y + h - 0.5], float)


def _match(found: list[np.ndarray], truth: np.ndarray) -> tuple[list[int | None], set[int]]:
    """Greedy nearest matching of found boxes to true boxes; returns per-truth index and used."""
    pairs = []
    for j, t in enumerate(truth):
        limit = 0.5 * min(t[2] - t[0], t[3] - t[1])
        for i, f in enumerate(found):
            d = float(np.linalg.norm(_centre(f) - _centre(t)))
            if d <= limit:
                pairs.append((d, j, i))
    of_truth: list[int | None] = [None] * len(truth)
    used: set[int] = set()
    for _, j, i in sorted(pairs):
        if of_truth[j] is None and i not in used:
            of_truth[j] = i
            used.add(i)
    return of_truth, used


def score_image(sample: scenes.Sample, found: list[np.ndarray]) -> dict[str, Any]:
    """Hits, misses and false positives of ``found`` boxes (detection px) on one sample."""
    truth = sample.boxes
    of_truth, used = _match(found, truth)
    cut = outline_boxes(sample.cut)
    _, on_cut = _match([f for i, f in enumerate(found) if i not in used], cut)
    rest = [f for i, f in enumerate(found) if i not in used]
    fps = [f for k, f in enumerate(rest) if k not in on_cut]
    on_look = sum(
        1
        for f in fps
        if len(sample.distractor_centres)
        and np.min(np.linalg.norm(sample.distractor_centres - _centre(f), axis=1)) < LOOKALIKE_PX
    )
    errors = [
        float(np.linalg.norm(_centre(found[i]) - _centre(truth[j]))) * DETECT_SCALE
        for j, i in enumerate(of_truth)
        if i is not None
    ]
    return {
        "hit": [i is not None for i in of_truth],
        "tilt": [float(t) for t in sample.tilts],
        "false_positives": len(fps),
        "on_lookalike": on_look,
        "centre_errors_px": errors,
        "lookalikes": len(sample.distractor_centres),
    }


def _fused(detector: Detector, sample: scenes.Sample) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The pipeline's fused integer boxes and, for the learned detector, the float boxes of the
    same detections (to measure the centre before rounding)."""
    pairs = []
    for image, source in ((sample.image, "original"), (sample.enhanced, "enhanced")):
        if isinstance(detector, OnnxDetector):
            pairs += detector.detect_with_boxes(image, source)
        else:
            pairs += [(d, _det_box(d)) for d in detector.detect(image, source)]
    fused = nms([d for d, _ in pairs])
    by_key = {(d.box, d.score, d.source): box for d, box in pairs}
    floats = [by_key[(d.box, d.score, d.source)] for d in fused]
    return [_det_box(d) for d in fused], floats if isinstance(detector, OnnxDetector) else []


def ring_scores(
    detector: OnnxDetector, samples: list[scenes.Sample], max_tilt_deg: float = 60.0
) -> np.ndarray:
    """For each ring up to ``max_tilt_deg`` in ``samples``: the best score of any detection on it,
    from either image (0 if none). A threshold t proposes the ring exactly when this is >= t.

    ``detector`` should run with a low threshold, since these scores are what the threshold is
    chosen on. They are taken before NMS: at a low threshold NMS would let a small stray box inside
    a ring stand for it (the nested-box rule), with the stray box's score.
    """
    out = []
    for s in samples:
        found = [
            (box, score) for image in (s.image, s.enhanced) for box, score in detector.boxes(image)
        ]
        for truth, tilt in zip(s.boxes, s.tilts, strict=True):
            if tilt > max_tilt_deg:
                continue
            limit = 0.5 * min(truth[2] - truth[0], truth[3] - truth[1])
            near = [
                score
                for box, score in found
                if np.linalg.norm(_centre(box) - _centre(truth)) <= limit
            ]
            out.append(max(near, default=0.0))
    return np.array(out, float)


def summarise(rows: list[dict[str, Any]], name: str, ms: list[float]) -> dict[str, Any]:
    """Recall by tilt band, precision, false positives and centre errors over ``rows``."""
    hits = [(h, t) for r in rows for h, t in zip(r["hit"], r["tilt"], strict=True)]
    bands = {}
    for lo, hi in TILT_BANDS:
        sel = [h for h, t in hits if lo <= t < hi]
        bands[f"{lo:.0f}-{hi:.0f}"] = {
            "rings": len(sel),
            "recall": round(float(np.mean(sel)), 5) if sel else None,
        }
    fine = []
    for lo in range(0, 70, 10):
        sel = [h for h, t in hits if lo <= t < lo + 10]
        if sel:
            fine.append({"tilt_deg": lo + 5, "rings": len(sel), "recall": float(np.mean(sel))})
    tp = sum(h for h, _ in hits)
    fp = sum(r["false_positives"] for r in rows)
    errors = [e for r in rows for e in r["centre_errors_px"]]
    return {
        "detector": name,
        "images": len(rows),
        "rings": len(hits),
        "found": tp,
        "recall_by_tilt": bands,
        "recall_by_tilt_10deg": fine,
        "recall_le45": bands["0-45"]["recall"],
        "recall_45_60": bands["45-60"]["recall"],
        "precision": round(tp / (tp + fp), 5) if tp + fp else None,
        "false_positives": fp,
        "false_positives_on_lookalikes": sum(r["on_lookalike"] for r in rows),
        "lookalikes_in_view": sum(r["lookalikes"] for r in rows),
        "centre_error_px": _stats(errors),
        "detect_ms": _stats(ms),
    }


def _stats(values: list[float]) -> dict[str, float] | None:
    if not values:
        return None
    a = np.array(values)
    return {
        "p50": round(float(np.median(a)), 3),
        "p95": round(float(np.percentile(a, 95)), 3),
        "max": round(float(a.max()), 3),
    }


def evaluate(
    images: int = 400,
    model: str | Path | None = None,
    progress: bool = True,
    workers: int = 2,
    compare: bool = True,
    seed: int = 0,
    clock: Callable[[], float] = time.perf_counter,
) -> tuple[dict[str, Any], dict[str, list[float]]]:
    """Measure the learned detector (and, with ``compare``, the classical one) on held-out images;
    the summary, and every centre error per detector (px) for plots.

    ``detect_ms`` is the time of both images (original and enhanced), run one after the other,
    with decoding and NMS.
    """
    learned = OnnxDetector(model)
    detectors: list[Detector] = [learned] + ([ClassicalDetector()] if compare else [])
    rows: dict[str, list[dict[str, Any]]] = {d.name: [] for d in detectors}
    rows["onnx_unrounded"] = []
    ms: dict[str, list[float]] = {d.name: [] for d in detectors}
    # Render everything first: rendering in other processes would slow the timed detections.
    bar = Progress(images, "render held-out images", enabled=progress)
    samples = list(bar.iterate(scenes.simulated("heldout", seed, images, workers)))
    for sample in Progress(images, "detect", enabled=progress).iterate(samples):
        for det in detectors:
            t0 = clock()
            boxes, floats = _fused(det, sample)
            ms[det.name].append((clock() - t0) * 1e3)
            rows[det.name].append(score_image(sample, boxes))
            if floats:
                rows["onnx_unrounded"].append(score_image(sample, floats))
    out: dict[str, Any] = {
        "stream": f"heldout seed {seed}",
        "model": str(learned.path),
        "onnx": summarise(rows["onnx"], "onnx", ms["onnx"]),
        "onnx_centre_error_unrounded_px": summarise(rows["onnx_unrounded"], "onnx", [])[
            "centre_error_px"
        ],
    }
    if compare:
        out["classical"] = summarise(rows["classical"], "classical", ms["classical"])
    errors = {n: [e for r in rows[n] for e in r["centre_errors_px"]] for n in rows}
    return out, errors


def text(result: dict[str, Any]) -> str:
    """A readable table of a detector bench result."""
    lines = [f"held-out images: {result['onnx']['images']} ({result['stream']})"]
    names = [n for n in ("onnx", "classical") if n in result]
    head = f"{'':34}" + "".join(f"{n:>14}" for n in names)
    lines.append(head)

    def row(label: str, get: Callable[[dict[str, Any]], Any]) -> None:
        cells = []
        for n in names:
            v = get(result[n])
            cells.append(
                f"{v:>14.4f}" if isinstance(v, float) else f"{'-' if v is None else v:>14}"
            )
        lines.append(f"{label:34}" + "".join(cells))

    for band in result["onnx"]["recall_by_tilt"]:
        row(f"recall, tilt {band} deg (rings)", functools.partial(_band, band=band))
    row("precision", lambda r: r["precision"])
    row("false positives", lambda r: r["false_positives"])
    row("  of which on look-alikes", lambda r: r["false_positives_on_lookalikes"])
    row("centre error p50 px (full res)", lambda r: (r["centre_error_px"] or {}).get("p50"))
    row("centre error p95 px (full res)", lambda r: (r["centre_error_px"] or {}).get("p95"))
    row("detect p50 ms (both images)", lambda r: (r["detect_ms"] or {}).get("p50"))
    un = result.get("onnx_centre_error_unrounded_px") or {}
    lines.append(
        f"onnx centre error before integer boxes: p50 {un.get('p50')} px, p95 {un.get('p95')} px"
    )
    return "\n".join(lines)


def _band(r: dict[str, Any], band: str) -> str:
    b = r["recall_by_tilt"][band]
    return "-" if b["recall"] is None else f"{b['recall']:.4f} ({b['rings']})"
