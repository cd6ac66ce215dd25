"""Stage 2, detect, learned: the single-stage ring detector, run by onnxruntime on the CPU.

The network (``ringlocd/training/net.py``, anchor-free in the CenterNet manner) sees one
detection image (half resolution, 640x400) repeated into 3 channels, as in the paper, and gives
on a grid of stride 4: a ring-centre heatmap (already through a sigmoid), the centre's offset
inside its cell, and the log of the box size. Decoding is numpy: local maxima of the heatmap
above the model's score threshold become boxes, and the pipeline's NMS fuses them with the boxes
from the other image. The threshold is part of the model: the training command calibrates it on
validation images and writes it into the ONNX file's metadata (THRESHOLD_KEY). This module is
the one place for the model's input and output layout; the training code imports it from here.

Only onnxruntime, numpy and OpenCV are imported: the daemon never loads torch.
"""

from __future__ import annotations

from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ringlocd.errors import BadFrame, ModelError
from ringlocd.pipeline.types import Detection

INPUT_NAME = "image"
OUTPUT_NAME = "maps"
INPUT_SIZE = (640, 400)  # width, height: the detection image of a 1280x800 frame
CHANNELS = 3  # the gray image repeated, as the paper feeds its network
STRIDE = 4  # detection-image pixels per output cell
HEAT, OFF_X, OFF_Y, LOG_W, LOG_H = range(5)  # output channels
THRESHOLD_KEY = "ringlocd.score_threshold"  # metadata: the heatmap peak that counts as a ring
MODEL_FILE = "ring_detector.onnx"


def shipped_model() -> Path:
    """Where the model shipped inside the package lies (``ringlocd/models/ring_detector.onnx``)."""
    return Path(str(resources.files("ringlocd") / "models" / MODEL_FILE))


def decode(maps: np.ndarray, threshold: float) -> list[tuple[np.ndarray, float]]:
    """Boxes (x0, y0, x1, y1 as float pixel edges) and scores from one (5, H, W) output.

    A ring is a local maximum of the heatmap (3x3) at or above ``threshold``; its box is its cell
    plus the regressed offset, with the regressed size. Ordered by position, so decoding is
    deterministic.
    """
    heat = maps[HEAT]
    peaks = (heat >= threshold) & (heat >= cv2.dilate(heat, np.ones((3, 3), np.uint8)))
    out = []
    for j, i in zip(*np.nonzero(peaks), strict=True):
        cx = (i + maps[OFF_X, j, i]) * STRIDE
        cy = (j + maps[OFF_Y, j, i]) * STRIDE
        w = np.exp(np.clip(maps[LOG_W, j, i], -2.0, 5.0)) * STRIDE
        h = np.exp(np.clip(maps[LOG_H, j, i], -2.0, 5.0)) * STRIDE
        box = np.array([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], np.float64)
        out.append((box, float(heat[j, i])))
    return out


def to_int_box(box: np.ndarray, shape: tuple[int, int]) -> tuple[int, int, int, int]:
    """A float (x0, y0, x1, y1) box as the pipeline's integer (x, y, w, h), clipped to ``shape``.

    The float box is in pixel-centre coordinates (pixel i spans i-0.5..i+0.5, as the training
    labels); the integer box covers pixels x..x+w-1, so its edges sit at x and x+w in the
    pipeline's corner convention (``Detection.centre`` is x + w/2). Hence the half-pixel shift.
    """
    h, w = shape
    x0 = int(np.clip(np.floor(box[0] + 0.5), 0, w - 1))
    y0 = int(np.clip(np.floor(box[1] + 0.5), 0, h - 1))
    x1 = int(np.clip(np.ceil(box[2] + 0.5), x0 + 1, w))
    y1 = int(np.clip(np.ceil(box[3] + 0.5), y0 + 1, h))
    return (x0, y0, x1 - x0, y1 - y0)


class OnnxDetector:
    """The learned detector as a pipeline :class:`~ringlocd.pipeline.detect.Detector`.

    ``threshold`` overrides the model's own (its THRESHOLD_KEY metadata), for calibration.
    ``threads`` is onnxruntime's intra-op thread count. The default, 1, suits the pipeline, which
    runs the original and the enhanced image side by side in two threads.
    """

    name = "onnx"

    def __init__(
        self,
        path: str | Path | None = None,
        threshold: float | None = None,
        threads: int = 1,
    ) -> None:
        self.path = Path(path) if path is not None else shipped_model()
        stat = self.path.stat() if self.path.is_file() else None
        key = (stat.st_mtime_ns, stat.st_size) if stat else None
        self._session = _open_session(self.path.resolve(), threads, key)
        self.threshold = (
            threshold if threshold is not None else _model_threshold(self.path, self._session)
        )

    def maps(self, image: np.ndarray) -> np.ndarray:
        """The network's (5, H/4, W/4) output for one uint8 detection image."""
        w, h = INPUT_SIZE
        if image.dtype != np.uint8 or image.shape != (h, w):
            raise BadFrame(
                f"the onnx detector takes {2 * w}x{2 * h} frames (detection image uint8 "
                f"{(h, w)}), got {image.dtype} {image.shape}; use --detector classical"
            )
        x = np.broadcast_to(image.astype(np.float32), (1, CHANNELS, h, w))
        out = self._session.run([OUTPUT_NAME], {INPUT_NAME: np.ascontiguousarray(x)})[0]
        return np.asarray(out[0])

    def boxes(self, image: np.ndarray) -> list[tuple[np.ndarray, float]]:
        """Float boxes (x0, y0, x1, y1, pixel edges) and scores on one detection image."""
        return decode(self.maps(image), self.threshold)

    def detect_with_boxes(
        self, image: np.ndarray, source: str
    ) -> list[tuple[Detection, np.ndarray]]:
        """Each detection with the float box it was rounded from (the bench measures both)."""
        return [
            (Detection(to_int_box(box, image.shape), score, source), box)
            for box, score in self.boxes(image)
        ]

    def detect(self, image: np.ndarray, source: str) -> list[Detection]:
        """Ring boxes on one detection image, as the pipeline's integer boxes."""
        return [d for d, _ in self.detect_with_boxes(image, source)]


@lru_cache(maxsize=8)
def _open_session(path: Path, threads: int, version: tuple[int, int] | None) -> Any:
    """An onnxruntime session for ``path``, checked against the layout above; ModelError if not.

    Sessions are shared (onnxruntime's ``run`` is thread-safe) and cached by the file's
    ``version`` (mtime, size), so every PipelineConfig does not reload the model.
    """
    import onnxruntime as ort

    if not path.is_file():
        raise ModelError(
            path,
            "model file not found (train one with `ringlocd train-detector`, "
            "or pick `--detector classical`)",
        )
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    try:
        session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as exc:
        raise ModelError(
            path,
            f"not a loadable ONNX model ({exc.__class__.__name__}: "
            f"{(str(exc).splitlines() or [''])[0][:200]})",
        ) from exc
    _check_layout(path, session)
    return session


def _check_layout(path: Path, session: Any) -> None:
    inputs = session.get_inputs()
    outputs = session.get_outputs()
    w, h = INPUT_SIZE
    want_in = [CHANNELS, h, w]
    if [i.name for i in inputs] != [INPUT_NAME] or list(inputs[0].shape[1:]) != want_in:
        got = [(i.name, i.shape) for i in inputs]
        raise ModelError(path, f"inputs are {got}, expected {INPUT_NAME!r} [N, {want_in}]")
    want_out = [5, h // STRIDE, w // STRIDE]
    if OUTPUT_NAME not in [o.name for o in outputs]:
        raise ModelError(path, f"no output named {OUTPUT_NAME!r}")
    shape = next(o.shape for o in outputs if o.name == OUTPUT_NAME)
    if list(shape[1:]) != want_out:
        raise ModelError(path, f"output {OUTPUT_NAME!r} is {shape}, expected [N, {want_out}]")


def _model_threshold(path: Path, session: Any) -> float:
    """The score threshold the model was calibrated with; ModelError if it has none."""
    meta = session.get_modelmeta().custom_metadata_map
    try:
        value = float(meta[THRESHOLD_KEY])
    except (KeyError, ValueError):
        raise ModelError(
            path, f"no valid {THRESHOLD_KEY!r} in its metadata (export it with train-detector)"
        ) from None
    if not 0.0 < value < 1.0:
        raise ModelError(path, f"{THRESHOLD_KEY} {value} is not in (0, 1)")
    return value
