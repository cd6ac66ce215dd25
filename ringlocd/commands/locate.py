"""``ringlocd locate``: an analysis command, every ring in each frame of a source."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from ringlocd.commands.common import add_detector, add_source, detector_of, positive


def add_parser(sub: Any) -> None:
    """The ``locate`` subcommand."""
    p = sub.add_parser(
        "locate", help="locate the rings in each frame of a source", description=main.__doc__
    )
    add_source(p)
    p.add_argument(
        "--method",
        choices=["refined", "traditional"],
        default="refined",
        help="refined: the full pipeline with its quality gates (default); "
        "traditional: the paper's section 2.1 baseline (2D circle centre mapped "
        "through the depth map, no 3D gates), for comparison only",
    )
    p.add_argument(
        "--format",
        choices=["jsonl", "table"],
        default="table",
        help="jsonl: one JSON object per frame; table: readable (default)",
    )
    p.add_argument(
        "--frames",
        type=positive,
        default=None,
        help="stop after N frames (default: until the source ends or Ctrl-C)",
    )
    add_detector(p)
    p.set_defaults(func=main)


def as_fast_as_it_can(source: str) -> str:
    """A take for analysis: replay://... with pace=fast unless the URL sets a pace."""
    if not source.startswith("replay://") or "pace=" in source:
        return source
    return source + ("&" if "?" in source else "?") + "pace=fast"


def main(args: argparse.Namespace) -> int:
    """Locate every ring in each frame of --source; print JSON lines or a table per frame.

    An analysis command: a take (replay:// or a directory) is read as fast as the pipeline goes,
    not at its recorded pace (add pace=recorded to the URL for that); the daemon keeps the pace.
    """
    from ringlocd.drivers import camera_for_url
    from ringlocd.errors import BadFrame, BadRecording, EndOfStream
    from ringlocd.pipeline import PipelineConfig, locate_pair
    from ringlocd.present import frame_json, frame_table

    config = PipelineConfig(method=args.method, detector=detector_of(args))
    failed = 0
    with camera_for_url(as_fast_as_it_can(args.source)) as cam:
        intr = cam.intrinsics
        count = 0
        while args.frames is None or count < args.frames:
            try:
                gray, depth = cam.acquire(args.mode)
                result = locate_pair(gray, depth, intr, config)
            except EndOfStream:
                break
            except (BadFrame, BadRecording) as exc:  # one bad frame: say so and go on
                print(f"ringlocd locate: frame {count}: {exc}", file=sys.stderr)
                failed += 1
                count += 1
                continue
            index = gray.seq if cam.scheme == "replay" else count
            if args.format == "jsonl":
                print(json.dumps(frame_json(index, result)), flush=True)
            else:
                print(frame_table(index, result), flush=True)
            count += 1
    return 1 if failed else 0
