"""``ringlocd status|latency|mode|watch``: ops clients of a running daemon, over Zenoh."""

from __future__ import annotations

import argparse
import json
from typing import Any

from ringlocd.commands.common import DEFAULT_CONNECT, positive
from ringlocd.modes import MODES


def _fetch(args: argparse.Namespace, leaf: str, parameters: str = "") -> dict[str, Any]:
    from ringlocd.service.ops import fetch

    connect = args.connect or DEFAULT_CONNECT
    return fetch(leaf, args.camera_id, connect, args.timeout, parameters, args.zenoh_config)


def status(args: argparse.Namespace) -> int:
    """Ask a running daemon for its health."""
    from ringlocd.service.ops import health_text

    doc = _fetch(args, "health")
    print(json.dumps(doc, indent=1) if args.json else health_text(doc))
    return 0 if doc["state"] in ("ok", "starting") else 1


def latency(args: argparse.Namespace) -> int:
    """Ask a running daemon for its per-stage and end-to-end latency."""
    from ringlocd.service.ops import latency_text

    doc = _fetch(args, "latency")
    print(json.dumps(doc, indent=1) if args.json else latency_text(doc))
    return 0


def mode(args: argparse.Namespace) -> int:
    """Show the daemon's quality mode, or change it."""
    doc = _fetch(args, "mode", f"set={args.set_mode}" if args.set_mode else "")
    print(json.dumps(doc) if args.json else f"{doc['camera_id']}: mode {doc['mode']}")
    return 0


def watch(args: argparse.Namespace) -> int:
    """Print poses as they arrive (a live view) until Ctrl-C or --count messages."""
    from ringlocd.service.ops import poses_text
    from ringlocd.service.ops import watch as follow

    connect = args.connect or DEFAULT_CONNECT
    for msg in follow(args.camera_id, connect, args.timeout, args.count, args.zenoh_config):
        print(json.dumps(msg) if args.json else poses_text(msg), flush=True)
    return 0


def add_parser(sub: Any) -> None:
    """The ``status``, ``latency``, ``mode`` and ``watch`` subcommands."""
    for name, func, text in (
        ("status", status, "health of a running daemon"),
        ("latency", latency, "latency of a running daemon"),
        ("mode", mode, "get or set a running daemon's mode"),
        ("watch", watch, "live view of a daemon's poses"),
    ):
        p = sub.add_parser(name, help=text, description=func.__doc__)
        _add_client(p, watching=name == "watch")
        if name == "mode":
            p.add_argument(
                "set_mode",
                nargs="?",
                choices=list(MODES),
                metavar="MODE",
                help=f"the mode to switch to: {', '.join(MODES)}",
            )
        if name == "watch":
            p.add_argument("--count", type=positive, default=None, help="stop after N messages")
        p.set_defaults(func=func)


def _add_client(p: argparse.ArgumentParser, watching: bool) -> None:
    p.add_argument(
        "--camera-id",
        default="*" if watching else "cam0",
        help="which daemon (default: %(default)s)",
    )
    p.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="Zenoh endpoint of the daemon or a router (default tcp/127.0.0.1:7447), repeatable",
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=10.0 if watching else 3.0,
        help="seconds to wait for an answer (default: %(default)s)",
    )
    p.add_argument(
        "--zenoh-config",
        default="",
        metavar="FILE",
        help="a Zenoh JSON5 client config (TLS certificates, user/password); --connect still "
        "applies",
    )
    p.add_argument("--json", action="store_true", help="print JSON")
