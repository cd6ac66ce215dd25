"""``ringlocd schema`` and ``ringlocd modes``: the published facts, printed."""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from typing import Any

from ringlocd.modes import MODES

MODE_COLUMNS = (
    "name",
    "acquisition_s",
    "gray_s",
    "depth_s",
    "cycle_s",
    "gray_exposure_us",
    "gray_gain",
    "flood",
    "projector",
    "depth_frames",
    "depth_resolution",
    "stereo_preset",
)


def add_parser(sub: Any) -> None:
    """The ``schema`` and ``modes`` subcommands."""
    p = sub.add_parser(
        "schema", help="print the JSON Schema of a Zenoh message", description=schema.__doc__
    )
    p.add_argument("name", choices=["poses", "health", "latency", "mode"], help="which message")
    p.set_defaults(func=schema)
    p = sub.add_parser("modes", help="show the quality-mode table", description=modes.__doc__)
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=modes)


def schema(args: argparse.Namespace) -> int:
    """Print the JSON Schema (draft 2020-12) of one Zenoh message: poses, health, latency or
    mode. The files ship in the package (ringlocd/schemas/); the daemon's tests validate every
    message against them."""
    from ringlocd.schema import json_schema

    print(json.dumps(json_schema(args.name), indent=2))
    return 0


def modes(args: argparse.Namespace) -> int:
    """Print the quality-mode table."""
    rows = [
        asdict(m)
        | {
            "depth_s": round(m.depth_s, 3),
            "cycle_s": round(m.cycle_s, 3),
            "gray_gain": round(m.gray_gain, 3),  # x the reference ISO: every mode as bright
        }
        for m in MODES.values()
    ]
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    widths = [max(len(c), *(len(str(r[c])) for r in rows)) for c in MODE_COLUMNS]
    print("  ".join(c.ljust(w) for c, w in zip(MODE_COLUMNS, widths, strict=True)))
    for r in rows:
        print("  ".join(str(r[c]).ljust(w) for c, w in zip(MODE_COLUMNS, widths, strict=True)))
    return 0
