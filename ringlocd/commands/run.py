"""``ringlocd run``: the daemon, what systemd starts."""

from __future__ import annotations

import argparse
import faulthandler
import logging
from pathlib import Path
from typing import Any

from ringlocd.commands.common import DEFAULT_SOURCE, add_detector, source_url
from ringlocd.modes import DEFAULT_MODE, MODES


def add_parser(sub: Any) -> None:
    """The ``run`` subcommand."""
    p = sub.add_parser("run", help="run the daemon (what systemd starts)", description=main.__doc__)
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        help="TOML config (see systemd/ringlocd.example.toml); options below override",
    )
    p.add_argument(
        "--source", type=source_url, default=None, help=f"camera URL (default {DEFAULT_SOURCE})"
    )
    p.add_argument(
        "--mode",
        choices=list(MODES),
        default=None,
        help=f"start-up quality mode (default {DEFAULT_MODE})",
    )
    p.add_argument("--camera-id", default=None, help="camera id, ringloc/<id>/... (default cam0)")
    p.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="Zenoh endpoint to listen on, repeatable (default tcp/127.0.0.1:7447)",
    )
    p.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="Zenoh endpoint to connect to (a router or peer), repeatable",
    )
    p.add_argument("--preview", action="store_true", help="publish JPEG previews")
    add_detector(p, from_config=True)
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run the daemon: acquire, locate, publish ring poses on ringloc/<camera-id>/poses."""
    from ringlocd.service.config import load_config
    from ringlocd.service.daemon import Daemon

    # Every thread's stack to stderr (the journal) on SIGABRT, which is what systemd sends when
    # the watchdog runs out, and on a crash in native code: a hang then says where it hung.
    faulthandler.enable(all_threads=True)
    logging.getLogger().setLevel(logging.DEBUG if args.verbose else logging.INFO)
    cfg = load_config(
        args.config,
        source=args.source,
        mode=args.mode,
        camera_id=args.camera_id,
        **{"zenoh.listen": args.listen, "zenoh.connect": args.connect},
        preview=True if args.preview else None,
        detector=args.detector,
        # --detector classical overrides the config's detector, and with it any model it names
        model=str(args.model) if args.model else ("" if args.detector == "classical" else None),
    )
    return Daemon(cfg).run()
