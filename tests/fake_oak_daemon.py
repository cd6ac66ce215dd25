"""``python -m tests.fake_oak_daemon ...``: the real daemon, with the OAK driver on the fake
depthai backend (no camera until ``--appear-after`` seconds). Used by test_oak.py."""

from __future__ import annotations

import argparse
import logging
import sys

from ringlocd.drivers.oak.camera import OakCamera
from ringlocd.service.config import load_config
from ringlocd.service.daemon import Daemon

from .fakes.fake_depthai import FakeOak


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--listen", required=True)
    p.add_argument("--appear-after", type=float, default=None)
    args = p.parse_args()
    logging.basicConfig(
        level=logging.INFO,
        stream=sys.stderr,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    backend = FakeOak(appear_after_s=args.appear_after).backend()
    cfg = load_config(
        None,
        source="oak://",
        mode="dynamic_fast",
        **{"zenoh.listen": [args.listen]},
        backoff_max_s=0.5,
    )
    return Daemon(cfg, camera_factory=lambda url, clock: OakCamera(url, backend=backend)).run()


if __name__ == "__main__":
    raise SystemExit(main())
