"""``python -m tests.faulty_pipeline_daemon --listen EP [--slow | --workers-fail]``: the real
daemon on the simulator, whose pipeline raises on its 2nd to 4th frame (a bug in the core must
cost frames, not the daemon), with DEGRADED_FOR_S shortened to 2 s so the return to ``ok`` is
quick. With ``--slow`` the pipeline takes 2.5 s a frame instead, on a real-time source (oneshot,
about 1 s a capture here), so the latest-wins slot must drop frames. With ``--workers-fail`` the
pipeline is sound but its 2 ring worker processes cannot start (as a broken install or TasksMax
would make them). Used by test_unattended.py."""

from __future__ import annotations

import argparse
import itertools
import logging
import sys
import time
from typing import Any

from ringlocd.service import daemon as daemon_module
from ringlocd.service import health as health_module
from ringlocd.service.config import load_config
from ringlocd.service.daemon import Daemon

_calls = itertools.count(1)
_real = daemon_module.locate_pair


def _sometimes_failing(*args: Any, **kwargs: Any) -> Any:
    if 2 <= next(_calls) <= 4:
        raise RuntimeError("injected pipeline bug")
    return _real(*args, **kwargs)


def _slow(*args: Any, **kwargs: Any) -> Any:
    time.sleep(2.5)
    return _real(*args, **kwargs)


def _workers_that_cannot_start(processes: int) -> Any:
    raise OSError(f"injected: {processes} ring workers cannot start")


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--listen", required=True)
    p.add_argument("--slow", action="store_true")
    p.add_argument("--workers-fail", action="store_true")
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, stream=sys.stderr)
    processes = 0
    if args.workers_fail:
        daemon_module.ring_processes = _workers_that_cannot_start  # type: ignore[assignment]
        health_module.DEGRADED_FOR_S = 2.0
        source, mode, processes = "sim://?seed=44&rings=2&clock=virtual", "static_balance", 2
    elif args.slow:
        daemon_module.locate_pair = _slow  # type: ignore[assignment]
        source, mode = "sim://?seed=45&rings=1", "oneshot"  # real time
    else:
        daemon_module.locate_pair = _sometimes_failing  # type: ignore[assignment]
        health_module.DEGRADED_FOR_S = 2.0
        source, mode = "sim://?seed=44&rings=1&clock=virtual", "static_balance"
    cfg = load_config(
        None, source=source, mode=mode, processes=processes, **{"zenoh.listen": [args.listen]}
    )
    return Daemon(cfg).run()


if __name__ == "__main__":
    raise SystemExit(main())
