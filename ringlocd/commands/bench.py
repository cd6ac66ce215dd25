"""``ringlocd bench ...``: where the speed and accuracy targets are measured (ringlocd/bench/)."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ringlocd.commands.common import add_detector, detector_of, non_negative, positive

Runner = Callable[[argparse.Namespace], tuple[dict[str, Any], str]]


def _accuracy(args: argparse.Namespace) -> tuple[dict[str, Any], str]:
    from ringlocd.bench import accuracy, report

    result = accuracy.run(args.frames_per_scene, args.out, detector_of(args), not args.json)
    return result, report.accuracy_text(result)


def _detector(args: argparse.Namespace) -> tuple[dict[str, Any], str]:
    from ringlocd.bench import detector

    result = detector.run(
        args.images, args.model, progress=not args.json, seed=args.seed, out_dir=args.out
    )
    return result, detector.text(result)


def _robustness(args: argparse.Namespace) -> tuple[dict[str, Any], str]:
    from ringlocd.bench import robustness

    result = robustness.run(
        args.scenes,
        args.frames,
        args.out,
        progress=not args.json,
        only=args.only,
        auto_exposure=not args.fixed_exposure,
    )
    return result, robustness.text(result)


def _soak(args: argparse.Namespace) -> tuple[dict[str, Any], str]:
    from ringlocd.bench import soak

    result = soak.run(args.frames, progress=not args.json, detector=args.detector)
    return result, soak.text(result)


def _igtl(args: argparse.Namespace) -> tuple[dict[str, Any], str]:
    from ringlocd.bench import igtl

    result = igtl.run(args.duration_s, progress=not args.json, out_dir=args.out)
    text = igtl.text(result)
    if args.json:
        result.pop("rss_series", None)
    return result, text


def _daemon(args: argparse.Namespace) -> tuple[dict[str, Any], str]:
    from ringlocd.bench import daemon

    result = daemon.run(args.frames, args.out, progress=not args.json, detector=args.detector)
    text = daemon.text(result)
    if args.json:
        result.pop("rss_series", None)
    return result, text


def _latency(args: argparse.Namespace) -> tuple[dict[str, Any], str]:
    from ringlocd.bench import latency, report

    result = latency.run(
        args.frames,
        detector_of(args),
        progress=not args.json,
        workers=args.workers,
        processes=args.processes,
    )
    return result, report.latency_text(result)


def main(args: argparse.Namespace) -> int:
    """Measure accuracy (repeatability, error against truth), robustness, latency, the detector,
    the daemon, the OpenIGTLink bridge or a soak, on the simulator; readable, or --json."""
    result, text = args.bench_run(args)
    if args.json:
        print(json.dumps({k: v for k, v in result.items() if k != "conditions"}, indent=1))
    else:
        print(text)
    return 0


def _bench(benches: Any, name: str, run: Runner, help: str) -> argparse.ArgumentParser:
    b: argparse.ArgumentParser = benches.add_parser(name, help=help)
    b.set_defaults(func=main, bench_run=run)
    return b


def _out(b: argparse.ArgumentParser, what: str) -> None:
    b.add_argument("--out", type=Path, default=None, help=f"directory for {what}")


def _json(b: argparse.ArgumentParser) -> None:
    b.add_argument("--json", action="store_true", help="print JSON")


def add_parser(sub: Any) -> None:
    """The ``bench`` subcommand and its benches."""
    p = sub.add_parser(
        "bench",
        help="benchmarks: accuracy, robustness, latency, detector, daemon, igtl, soak",
        description=main.__doc__,
    )
    benches = p.add_subparsers(dest="bench", required=True, metavar="BENCH")
    _add_accuracy_and_detector(benches)
    _add_daemon_benches(benches)
    _add_robustness_and_latency(benches)


def _add_accuracy_and_detector(benches: Any) -> None:
    b = _bench(
        benches,
        "accuracy",
        _accuracy,
        "repeatability and error against truth, refined vs traditional, on a simulated suite "
        "(a few minutes)",
    )
    _out(b, "accuracy.json and PNG plots (default: none written)")
    b.add_argument(
        "--frames-per-scene",
        type=positive,
        default=10,
        help="captures of each static scene (default: %(default)s)",
    )
    add_detector(b)
    _json(b)
    b = _bench(
        benches,
        "detector",
        _detector,
        "the detector alone on held-out simulated images: recall by tilt, precision, "
        "box-centre error, learned vs classical",
    )
    b.add_argument("--images", type=positive, default=400, help="images (default: %(default)s)")
    b.add_argument("--seed", type=int, default=0, help="held-out stream seed (default: 0)")
    b.add_argument(
        "--model", type=Path, default=None, metavar="FILE", help="ONNX model (default: shipped)"
    )
    _out(b, "detector.json and a plot")
    _json(b)


def _add_daemon_benches(benches: Any) -> None:
    b = _bench(
        benches,
        "daemon",
        _daemon,
        "end-to-end latency to a Zenoh subscriber and to an OpenIGTLink client, and the "
        "daemon's RSS over many frames (a subprocess on a looped sim take)",
    )
    b.add_argument("--frames", type=positive, default=10000, help="frames (default: 10000)")
    _out(b, "daemon.json and a plot")
    add_detector(b, model=False)
    _json(b)
    b = _bench(
        benches,
        "igtl",
        _igtl,
        "the OpenIGTLink bridge under load: poses at 30 Hz from a synthetic publisher, ten "
        "clients (one stalled); every message to every live client in order, RSS flat",
    )
    b.add_argument(
        "--duration-s", type=positive, default=600, help="seconds of load (default: 600)"
    )
    _out(b, "the bridge's log")
    _json(b)
    b = _bench(
        benches,
        "soak",
        _soak,
        "many frames with faults mixed in: crashes, bad poses, memory (a daemon subprocess on "
        "a looped sim take)",
    )
    b.add_argument("--frames", type=positive, default=10000, help="frames (default: 10000)")
    add_detector(b, model=False)
    _json(b)


def _add_robustness_and_latency(benches: Any) -> None:
    from ringlocd.service.config import DaemonConfig  # the daemon's default is the bench's

    b = _bench(
        benches,
        "robustness",
        _robustness,
        "every imaging variation axis (blur, light, sensor, ring and skin, depth artefacts) "
        "at 3-4 levels, plus the modes and a mixed row: recall, false poses, error p95, MDM and "
        "r95 coverage per cell (about 1 s per frame on 2 cores)",
    )
    b.add_argument("--scenes", type=positive, default=3, help="scenes per cell (default: 3)")
    b.add_argument("--frames", type=positive, default=4, help="captures per scene (default: 4)")
    b.add_argument(
        "--only", default=None, metavar="TEXT", help="only the cells whose name contains TEXT"
    )
    b.add_argument(
        "--fixed-exposure",
        action="store_true",
        help="every capture at the mode's exposure (default: each capture at the exposure the "
        "previous one's rings asked for, as the daemon does)",
    )
    _out(b, "robustness.json and .png")
    _json(b)
    b = _bench(
        benches, "latency", _latency, "per-stage p50/p95/p99 per 1280x800 frame, 1 and 4 rings"
    )
    b.add_argument("--frames", type=positive, default=60, help="frames per scene (default: 60)")
    b.add_argument(
        "--workers",
        type=positive,
        default=DaemonConfig.workers,
        help="pool threads per frame beside the caller's, as the daemon's [pipeline] workers "
        f"(default: {DaemonConfig.workers}, the daemon's default)",
    )
    b.add_argument(
        "--processes",
        type=non_negative,
        default=DaemonConfig.processes,
        help="worker processes for the rings, as the daemon's [pipeline] processes; 0 runs them "
        f"on the threads (default: {DaemonConfig.processes}, the daemon's default)",
    )
    add_detector(b)
    _json(b)
