"""``ringlocd record``: write a take from any source."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from ringlocd.commands.common import add_detector, add_source, detector_of, positive
from ringlocd.errors import ConfigError


def add_parser(sub: Any) -> None:
    """The ``record`` subcommand."""
    p = sub.add_parser(
        "record",
        help="record a take (ringloc.recording/1) from any source",
        description=main.__doc__,
    )
    add_source(p)
    p.add_argument("--frames", type=positive, required=True, help="acquisitions to record")
    p.add_argument("--out", type=Path, required=True, help="take directory to create")
    p.add_argument("--camera-id", default="cam0", help="camera id written to camera.json")
    p.add_argument(
        "--keep-hard",
        action="store_true",
        help="write only the hard cases: frames with a rejected proposal, or where the "
        "learned (--detector onnx, --model) and the classical detector disagree",
    )
    add_detector(p)
    p.add_argument("--json", action="store_true", help="print a JSON summary instead of text")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Record --frames acquisitions from --source into the take directory --out.

    With --keep-hard only the hard cases are written: frames where the pipeline rejected a
    proposal, or where the learned and the classical detector disagree (each kept frame's reasons
    go to stderr). Such a take, from sim://, is extra training data for `train-detector`.
    """
    from ringlocd.drivers import camera_for_url
    from ringlocd.pipeline.detect import ClassicalDetector
    from ringlocd.pipeline.hard import hard_reasons
    from ringlocd.progress import Progress
    from ringlocd.recording import TakeWriter

    if args.keep_hard and args.detector != "onnx":
        raise ConfigError(
            "--keep-hard compares the learned detector with the classical one: "
            "it needs --detector onnx"
        )
    learned = detector_of(args) if args.keep_hard else None
    with (
        camera_for_url(args.source) as cam,
        TakeWriter(args.out, cam.intrinsics, args.camera_id) as writer,
    ):
        bar = Progress(args.frames, "record", enabled=not args.json)
        for i in bar.iterate(range(args.frames)):
            gray, depth = cam.acquire(args.mode)
            if learned is not None:
                reasons = hard_reasons(gray, depth, cam.intrinsics, learned, ClassicalDetector())
                if not reasons:
                    continue
                print(f"ringlocd record: frame {i} kept: {'; '.join(reasons)}", file=sys.stderr)
            writer.write(i, gray, depth)
    summary = {
        "out": str(args.out),
        "frames": writer.count,
        "acquired": args.frames,
        "source": args.source,
        "mode": args.mode,
        "keep_hard": args.keep_hard,
    }
    if args.json:
        print(json.dumps(summary))
    else:
        kept = f" (the hard cases of {args.frames})" if args.keep_hard else ""
        print(f"wrote {writer.count} frames{kept} from {args.source} ({args.mode}) to {args.out}")
    return 0
