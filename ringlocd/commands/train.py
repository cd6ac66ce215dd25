"""``ringlocd train-detector``: train the learned detector (needs the train extra: torch)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from ringlocd.commands.common import non_negative, positive
from ringlocd.errors import ConfigError


def add_parser(sub: Any) -> None:
    """The ``train-detector`` subcommand."""
    p = sub.add_parser(
        "train-detector",
        help="train the learned detector on simulated images and export it as ONNX "
        "(needs the train extra: torch)",
        description=main.__doc__,
    )
    p.add_argument("--out", type=Path, required=True, help="the .onnx file to write")
    p.add_argument("--images", type=positive, default=None, help="simulated training images")
    p.add_argument("--epochs", type=positive, default=None, help="passes over the images")
    p.add_argument(
        "--seed", type=non_negative, default=None, help="seed of the data and the weights"
    )
    p.add_argument(
        "--extra-take",
        action="append",
        default=[],
        type=Path,
        metavar="DIR",
        help="a take with truth (from sim://, e.g. `record --keep-hard`) to add, repeatable",
    )
    p.add_argument(
        "--eval-images",
        type=non_negative,
        default=None,
        help="held-out images measured after training for the model card (0: none)",
    )
    p.add_argument(
        "--calibration-images",
        type=non_negative,
        default=None,
        help="validation images the score threshold is chosen on (0: a fixed 0.35)",
    )
    p.add_argument("--json", action="store_true", help="print the model card as JSON")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Render simulated training images, train the ring detector, export ONNX and its model card.

    With the defaults (TrainConfig in ringlocd/training/train.py) two otherwise idle CPU cores
    take about 1 h 30 (the shipped model: 40 min to render the 2000 training images over the
    variation layer, 37 min for the 40 epochs, 9 min for the calibration and held-out images;
    other work beside it stretches that). The same arguments give the same model. Needs torch:
    pip install -e '.[train]'.
    """
    from dataclasses import replace

    try:
        from ringlocd.training.train import TrainConfig, card_markdown, run
    except ModuleNotFoundError as exc:
        if exc.name not in ("torch", "onnx"):
            raise
        raise ConfigError(
            f"train-detector needs {exc.name}, from the train extra: pip install -e '.[train]' "
            "(torch==2.13.0, the CPU build)"
        ) from None
    cfg = TrainConfig()
    for key in ("images", "epochs", "seed", "eval_images", "calibration_images"):
        if getattr(args, key) is not None:  # the argparse types checked the ranges
            cfg = replace(cfg, **{key: getattr(args, key)})
    cfg = replace(cfg, extra_takes=tuple(str(t) for t in args.extra_take))

    def say(message: str) -> None:
        if not args.json:
            print(f"train-detector: {message}", file=sys.stderr)

    card = run(cfg, args.out, progress=not args.json, on_phase=say)
    if args.json:
        print(json.dumps(card, indent=1))
    else:
        print(card_markdown(card))
        print(f"wrote {args.out} and its model card {args.out.with_suffix('.card.md')}")
    return 0
