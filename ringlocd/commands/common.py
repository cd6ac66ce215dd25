"""What every command group shares: the source and detector options and argparse types."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from ringlocd.modes import DEFAULT_MODE, MODES

DEFAULT_SOURCE = "sim://"
DEFAULT_CONNECT = ["tcp/127.0.0.1:7447"]


def source_url(value: str) -> str:
    """An argparse type: a URL, or a plain directory as shorthand for replay:///abs/dir."""
    if "://" not in value and Path(value).is_dir():
        return f"replay://{Path(value).resolve()}"
    return value


def positive(text: str) -> int:
    """An argparse type: a whole number of at least 1."""
    n = _whole(text)
    if n < 1:
        raise argparse.ArgumentTypeError(f"{n} must be at least 1")
    return n


def non_negative(text: str) -> int:
    """An argparse type: a whole number of at least 0."""
    n = _whole(text)
    if n < 0:
        raise argparse.ArgumentTypeError(f"{n} must be at least 0")
    return n


def _whole(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None


def add_source(p: argparse.ArgumentParser) -> None:
    """``--source`` and ``--mode``."""
    p.add_argument(
        "--source",
        type=source_url,
        default=DEFAULT_SOURCE,
        help="camera URL: sim://?seed=1&rings=2..., replay:///abs/take, oak://[id], "
        "or a take directory (default: %(default)s)",
    )
    p.add_argument(
        "--mode",
        choices=list(MODES),
        default=DEFAULT_MODE,
        help="quality mode (default: %(default)s); see `ringlocd modes`",
    )


def add_detector(p: argparse.ArgumentParser, model: bool = True, from_config: bool = False) -> None:
    """``--detector`` (and ``--model``)."""
    from ringlocd.pipeline.detect import DEFAULT_DETECTOR, DETECTORS

    p.add_argument(
        "--detector",
        choices=DETECTORS,
        default=None if from_config else DEFAULT_DETECTOR,
        help="ring proposals: onnx, the learned detector shipped in the package (default"
        f"{', or as the config says' if from_config else ''}), or classical, the paper's "
        "thresholding chain",
    )
    if model:
        p.add_argument(
            "--model",
            type=Path,
            default=None,
            metavar="FILE",
            help="ONNX model for --detector onnx (default: the shipped ringlocd/models/"
            "ring_detector.onnx)",
        )


def detector_of(args: argparse.Namespace) -> Any:
    """The detector ``--detector`` and ``--model`` ask for."""
    from ringlocd.pipeline.detect import make_detector

    return make_detector(args.detector, getattr(args, "model", None))
