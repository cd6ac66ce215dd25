"""The ``ringlocd`` command line: it assembles the command groups of ``ringlocd/commands/``."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from ringlocd import __version__
from ringlocd.commands import bench, devices, info, locate, ops, record, run, train
from ringlocd.errors import RinglocError

# In the order `ringlocd --help` lists them.
GROUPS = (record, locate, bench, run, train, ops, devices, info)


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
    for group in GROUPS:
        group.add_parser(sub)
    from ringlocd.service.igtl import bridge  # a service process of its own, with its parser

    bridge.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ringlocd`` console script."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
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
    except BrokenPipeError:  # `ringlocd locate | head`: the reader left; that is not an error
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    raise SystemExit(main())
