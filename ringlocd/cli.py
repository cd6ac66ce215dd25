"""The ``ringlocd`` command line. It only parses arguments and calls the core and the drivers."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from ringlocd import __version__
from ringlocd.errors import RinglocError
from ringlocd.modes import DEFAULT_MODE, MODES

log = logging.getLogger(__name__)

DEFAULT_SOURCE = "sim://"


def _source(value: str) -> str:
    """Accept a URL, or a plain directory as shorthand for replay:///abs/dir."""
    if "://" not in value and Path(value).is_dir():
        return f"replay://{Path(value).resolve()}"
    return value


def _add_source(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--source",
        type=_source,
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


def cmd_record(args: argparse.Namespace) -> int:
    """Record --frames acquisitions from --source into the take directory --out."""
    from ringlocd.drivers import camera_for_url
    from ringlocd.progress import Progress
    from ringlocd.recording import TakeWriter

    with (
        camera_for_url(args.source) as cam,
        TakeWriter(args.out, cam.intrinsics, args.camera_id) as writer,
    ):
        for i in Progress(range(args.frames), args.frames, "record", enabled=not args.json):
            gray, depth = cam.acquire(args.mode)
            writer.write(i, gray, depth)
    summary = {
        "out": str(args.out),
        "frames": writer.count,
        "source": args.source,
        "mode": args.mode,
    }
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"wrote {writer.count} frames from {args.source} ({args.mode}) to {args.out}")
    return 0


def cmd_modes(args: argparse.Namespace) -> int:
    """Print the quality-mode table."""
    from dataclasses import asdict

    rows = [asdict(m) | {"depth_s": round(m.depth_s, 3)} for m in MODES.values()]
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    cols = [
        "name",
        "acquisition_s",
        "gray_s",
        "depth_s",
        "gray_exposure_us",
        "flood",
        "projector",
        "depth_frames",
        "depth_resolution",
        "stereo_preset",
    ]
    widths = [max(len(c), *(len(str(r[c])) for r in rows)) for c in cols]
    print("  ".join(c.ljust(w) for c, w in zip(cols, widths, strict=True)))
    for r in rows:
        print("  ".join(str(r[c]).ljust(w) for c, w in zip(cols, widths, strict=True)))
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand."""
    parser = argparse.ArgumentParser(
        prog="ringlocd",
        description="Ring-marker localisation for CT-guided puncture: acquire gray and depth "
        "from an OAK-D Pro (or the simulator, or a recorded take), locate every "
        "ring, and publish ring-centre poses over Zenoh.",
    )
    parser.add_argument("--version", action="version", version=f"ringlocd {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging on stderr")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser(
        "record",
        help="record a take (ringloc.recording/1) from any source",
        description=cmd_record.__doc__,
    )
    _add_source(p)
    p.add_argument("--frames", type=int, required=True, help="number of acquisitions to record")
    p.add_argument("--out", type=Path, required=True, help="take directory to create")
    p.add_argument("--camera-id", default="cam0", help="camera id written to camera.json")
    p.add_argument("--json", action="store_true", help="print a JSON summary instead of text")
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("modes", help="show the quality-mode table", description=cmd_modes.__doc__)
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=cmd_modes)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ringlocd`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    if getattr(args, "frames", 1) is not None and getattr(args, "frames", 1) < 1:
        parser.error("--frames must be at least 1")
    try:
        return int(args.func(args))
    except RinglocError as exc:
        print(f"ringlocd {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except FileExistsError as exc:
        print(f"ringlocd {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
