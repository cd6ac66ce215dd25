"""``ringlocd devices``, and the first-day ``check`` and ``verify`` (ringlocd/check.py, phantom.py):
the commands about a camera itself."""

from __future__ import annotations

import argparse
import json
from typing import Any

from ringlocd.commands.common import source_url


def add_parser(sub: Any) -> None:
    """The ``devices``, ``check`` and ``verify`` subcommands."""
    from ringlocd import check, phantom

    p = sub.add_parser(
        "devices",
        help="list OAK cameras on USB (speed, permissions, ids)",
        description=main.__doc__,
    )
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=main)
    check.add_parser(sub, source_url)
    phantom.add_parser(sub, source_url)


def main(args: argparse.Namespace) -> int:
    """List OAK cameras on the USB bus: state, speed, permissions, and depthai's device ids."""
    from ringlocd.drivers.oak.discover import discover

    cams = discover()
    if args.json:
        print(json.dumps(cams, indent=1))
        return 0
    if not cams:
        print("no OAK devices on the USB bus")
    for c in cams:
        print(
            f"{c['port_path']:<10} {c['state']:<10} USB {c['speed']:<10} "
            f"{c['device_id'] or '-':<20} {c['problem'] or 'ok'}"
        )
    return 0
