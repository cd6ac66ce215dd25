"""The ``ringlocd`` command line. It only parses arguments and calls the core and the drivers."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ringlocd import __version__
from ringlocd.errors import ConfigError, RinglocError
from ringlocd.modes import DEFAULT_MODE, MODES

log = logging.getLogger(__name__)

DEFAULT_SOURCE = "sim://"
DEFAULT_CONNECT = ["tcp/127.0.0.1:7447"]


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


def _add_detector(
    p: argparse.ArgumentParser, model: bool = True, from_config: bool = False
) -> None:
    from ringlocd.pipeline.detect import DEFAULT_DETECTOR, DETECTORS

    p.add_argument(
        "--detector",
        choices=DETECTORS,
        default=None if from_config else DEFAULT_DETECTOR,
        help="ring proposals: onnx, the learned detector shipped in the package (default"
        f"{', or as the config says' if from_config else ''}), or classical, the paper's "
        "thresholding chain",
    )
    if model:
        p.add_argument(
            "--model",
            type=Path,
            default=None,
            metavar="FILE",
            help="ONNX model for --detector onnx (default: the shipped ringlocd/models/"
            "ring_detector.onnx)",
        )


def _detector(args: argparse.Namespace) -> Any:
    from ringlocd.pipeline.detect import make_detector

    return make_detector(args.detector, getattr(args, "model", None))


def cmd_record(args: argparse.Namespace) -> int:
    """Record --frames acquisitions from --source into the take directory --out.

    With --keep-hard only the hard cases are written: frames where the pipeline rejected a
    proposal, or where the learned and the classical detector disagree (each kept frame's reasons
    go to stderr). Such a take, from sim://, is extra training data for `train-detector`.
    """
    from ringlocd.drivers import camera_for_url
    from ringlocd.pipeline.detect import ClassicalDetector
    from ringlocd.pipeline.hard import hard_reasons
    from ringlocd.progress import Progress
    from ringlocd.recording import TakeWriter

    if args.keep_hard and args.detector != "onnx":
        raise ConfigError(
            "--keep-hard compares the learned detector with the classical one: "
            "it needs --detector onnx"
        )
    learned = _detector(args) if args.keep_hard else None
    with (
        camera_for_url(args.source) as cam,
        TakeWriter(args.out, cam.intrinsics, args.camera_id) as writer,
    ):
        bar = Progress(args.frames, "record", enabled=not args.json)
        for i in bar.iterate(range(args.frames)):
            gray, depth = cam.acquire(args.mode)
            if learned is not None:
                reasons = hard_reasons(gray, depth, cam.intrinsics, learned, ClassicalDetector())
                if not reasons:
                    continue
                print(f"ringlocd record: frame {i} kept: {'; '.join(reasons)}", file=sys.stderr)
            writer.write(i, gray, depth)
    summary = {
        "out": str(args.out),
        "frames": writer.count,
        "acquired": args.frames,
        "source": args.source,
        "mode": args.mode,
        "keep_hard": args.keep_hard,
    }
    if args.json:
        print(json.dumps(summary))
    else:
        kept = f" (the hard cases of {args.frames})" if args.keep_hard else ""
        print(f"wrote {writer.count} frames{kept} from {args.source} ({args.mode}) to {args.out}")
    return 0


def _as_fast_as_it_can(source: str) -> str:
    """A take for analysis: replay://... with pace=fast unless the URL sets a pace."""
    if not source.startswith("replay://") or "pace=" in source:
        return source
    return source + ("&" if "?" in source else "?") + "pace=fast"


def cmd_locate(args: argparse.Namespace) -> int:
    """Locate every ring in each frame of --source; print JSON lines or a table per frame.

    An analysis command: a take (replay:// or a directory) is read as fast as the pipeline goes,
    not at its recorded pace (add pace=recorded to the URL for that); the daemon keeps the pace.
    """
    from ringlocd.drivers import camera_for_url
    from ringlocd.errors import BadFrame, BadRecording, EndOfStream
    from ringlocd.pipeline import PipelineConfig, locate_pair
    from ringlocd.present import frame_json, frame_table

    config = PipelineConfig(method=args.method, detector=_detector(args))
    failed = 0
    with camera_for_url(_as_fast_as_it_can(args.source)) as cam:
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


def _positive(text: str) -> int:
    """An argparse type: a whole number of at least 1."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"{n} must be at least 1")
    return n


def cmd_bench(args: argparse.Namespace) -> int:
    """Measure accuracy (repeatability, error against truth) or latency on the simulator."""
    from ringlocd.bench import report

    if args.bench == "accuracy":
        from ringlocd.bench import accuracy

        result = accuracy.run(
            args.frames_per_scene, args.out, _detector(args), progress=not args.json
        )
        text = report.accuracy_text(result)
    elif args.bench == "detector":
        from ringlocd.bench import detector

        result = detector.run(
            args.images, args.model, progress=not args.json, seed=args.seed, out_dir=args.out
        )
        text = detector.text(result)
    elif args.bench == "robustness":
        from ringlocd.bench import robustness

        result = robustness.run(
            args.scenes, args.frames, args.out, progress=not args.json, only=args.only
        )
        text = robustness.text(result)
    elif args.bench == "soak":
        from ringlocd.bench import soak

        result = soak.run(args.frames, progress=not args.json, detector=args.detector)
        text = soak.text(result)
    elif args.bench == "igtl":
        from ringlocd.bench import igtl

        result = igtl.run(args.duration_s, progress=not args.json, out_dir=args.out)
        result.pop("rss_series", None) if args.json else None
        text = igtl.text(result)
    elif args.bench == "daemon":
        from ringlocd.bench import daemon

        result = daemon.run(args.frames, args.out, progress=not args.json, detector=args.detector)
        result.pop("rss_series", None) if args.json else None
        text = daemon.text(result)
    else:
        from ringlocd.bench import latency

        result = latency.run(args.frames, _detector(args), progress=not args.json)
        text = report.latency_text(result)
    if args.json:
        print(json.dumps({k: v for k, v in result.items() if k != "conditions"}, indent=1))
    else:
        print(text)
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    """Run the daemon: acquire, locate, publish ring poses on ringloc/<camera-id>/poses."""
    from ringlocd.service.config import load_config
    from ringlocd.service.daemon import Daemon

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


def cmd_train_detector(args: argparse.Namespace) -> int:
    """Render simulated training images, train the ring detector, export ONNX and its model card.

    Defaults (see TrainConfig in ringlocd/training/train.py) finish in well under an hour on two
    CPU cores. The same arguments give the same model. Needs torch: pip install -e '.[train]'.
    """
    from dataclasses import replace

    try:
        from ringlocd.training.train import TrainConfig, run
    except ModuleNotFoundError as exc:
        if exc.name not in ("torch", "onnx"):
            raise
        raise ConfigError(
            f"train-detector needs {exc.name}, from the train extra: pip install -e '.[train]' "
            "(torch==2.13.0, the CPU build)"
        ) from None
    cfg = TrainConfig()
    for key in ("images", "epochs", "seed", "eval_images", "calibration_images"):
        value = getattr(args, key)
        if value is not None:
            if value < (0 if key in ("seed", "eval_images", "calibration_images") else 1):
                raise ConfigError(f"--{key.replace('_', '-')}: {value} is out of range")
            cfg = replace(cfg, **{key: value})
    cfg = replace(cfg, extra_takes=tuple(str(t) for t in args.extra_take))
    say = (
        (lambda _: None)
        if args.json
        else (lambda m: print(f"train-detector: {m}", file=sys.stderr))
    )
    card = run(cfg, args.out, progress=not args.json, on_phase=say)
    if args.json:
        print(json.dumps(card, indent=1))
    else:
        from ringlocd.training.train import card_markdown

        print(card_markdown(card))
        print(f"wrote {args.out} and its model card {args.out.with_suffix('.card.md')}")
    return 0


def _ops(args: argparse.Namespace, leaf: str, parameters: str = "") -> dict[str, Any]:
    from ringlocd.service.ops import fetch

    return fetch(
        leaf,
        args.camera_id,
        args.connect or DEFAULT_CONNECT,
        args.timeout,
        parameters,
        args.zenoh_config,
    )


def cmd_status(args: argparse.Namespace) -> int:
    """Ask a running daemon for its health."""
    from ringlocd.service.ops import health_text

    doc = _ops(args, "health")
    print(json.dumps(doc, indent=1) if args.json else health_text(doc))
    return 0 if doc["state"] in ("ok", "starting") else 1


def cmd_latency(args: argparse.Namespace) -> int:
    """Ask a running daemon for its per-stage and end-to-end latency."""
    from ringlocd.service.ops import latency_text

    doc = _ops(args, "latency")
    print(json.dumps(doc, indent=1) if args.json else latency_text(doc))
    return 0


def cmd_mode(args: argparse.Namespace) -> int:
    """Show the daemon's quality mode, or change it."""
    doc = _ops(args, "mode", f"set={args.set_mode}" if args.set_mode else "")
    print(json.dumps(doc) if args.json else f"{doc['camera_id']}: mode {doc['mode']}")
    return 0


def cmd_watch(args: argparse.Namespace) -> int:
    """Print poses as they arrive (a live view) until Ctrl-C or --count messages."""
    from ringlocd.service.ops import poses_text, watch

    for msg in watch(
        args.camera_id, args.connect or DEFAULT_CONNECT, args.timeout, args.count, args.zenoh_config
    ):
        print(json.dumps(msg) if args.json else poses_text(msg), flush=True)
    return 0


def cmd_devices(args: argparse.Namespace) -> int:
    """List OAK cameras on the USB bus: state, speed, permissions, and depthai's device ids."""
    import usb.core

    from ringlocd.drivers.oak.usb import list_cameras

    try:
        cams = [c.as_dict() for c in list_cameras()]
    except usb.core.NoBackendError:
        raise ConfigError("pyusb found no libusb backend: apt-get install libusb-1.0-0") from None
    ids: dict[str, str] = {}
    if cams:  # depthai takes seconds to search, so only ask it when there is something to name
        from ringlocd.drivers.oak.camera import default_backend

        with contextlib.suppress(Exception):  # depthai's view is extra; the USB list stands alone
            ids = {d.name: d.device_id for d in default_backend().list_devices()}
    for c in cams:
        c["device_id"] = ids.get(c["port_path"], "")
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


def cmd_schema(args: argparse.Namespace) -> int:
    """Print the JSON Schema (draft 2020-12) of one Zenoh message: poses, health, latency or
    mode. The files ship in the package (ringlocd/schemas/); the daemon's tests validate every
    message against them."""
    from ringlocd.schema import json_schema

    print(json.dumps(json_schema(args.name), indent=2))
    return 0


def cmd_modes(args: argparse.Namespace) -> int:
    """Print the quality-mode table."""
    from dataclasses import asdict

    rows = [
        asdict(m) | {"depth_s": round(m.depth_s, 3), "cycle_s": round(m.cycle_s, 3)}
        for m in MODES.values()
    ]
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    cols = [
        "name",
        "acquisition_s",
        "gray_s",
        "depth_s",
        "cycle_s",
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
    p.add_argument(
        "--keep-hard",
        action="store_true",
        help="write only the hard cases: frames with a rejected proposal, or where the "
        "learned (--detector onnx, --model) and the classical detector disagree",
    )
    _add_detector(p)
    p.add_argument("--json", action="store_true", help="print a JSON summary instead of text")
    p.set_defaults(func=cmd_record)

    p = sub.add_parser(
        "locate", help="locate the rings in each frame of a source", description=cmd_locate.__doc__
    )
    _add_source(p)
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
        type=int,
        default=None,
        help="stop after N frames (default: until the source ends or Ctrl-C)",
    )
    _add_detector(p)
    p.set_defaults(func=cmd_locate)

    p = sub.add_parser(
        "bench",
        help="benchmarks: accuracy, robustness, latency, detector, daemon, igtl, soak",
        description=cmd_bench.__doc__,
    )
    bench = p.add_subparsers(dest="bench", required=True, metavar="BENCH")
    b = bench.add_parser(
        "accuracy",
        help="repeatability and error against truth, refined vs "
        "traditional, on a simulated suite (a few minutes)",
    )
    b.add_argument(
        "--out",
        type=Path,
        default=None,
        help="directory for accuracy.json and PNG plots (default: none written)",
    )
    b.add_argument(
        "--frames-per-scene",
        type=int,
        default=10,
        help="captures of each static scene (default: %(default)s)",
    )
    _add_detector(b)
    b.add_argument("--json", action="store_true", help="print the summary as JSON")
    b.set_defaults(func=cmd_bench)
    b = bench.add_parser(
        "detector",
        help="the detector alone on held-out simulated images: recall by tilt, precision, "
        "box-centre error, learned vs classical",
    )
    b.add_argument("--images", type=int, default=400, help="images (default: %(default)s)")
    b.add_argument(
        "--seed", type=int, default=0, help="held-out stream seed (default: %(default)s)"
    )
    b.add_argument(
        "--model", type=Path, default=None, metavar="FILE", help="ONNX model (default: shipped)"
    )
    b.add_argument("--out", type=Path, default=None, help="directory for detector.json and a plot")
    b.add_argument("--json", action="store_true", help="print JSON")
    b.set_defaults(func=cmd_bench)
    b = bench.add_parser(
        "daemon",
        help="end-to-end latency to a Zenoh subscriber and the "
        "daemon's RSS over many frames (a subprocess on a looped sim take)",
    )
    b.add_argument("--frames", type=int, default=10000, help="frames (default: %(default)s)")
    b.add_argument("--out", type=Path, default=None, help="directory for daemon.json and a plot")
    _add_detector(b, model=False)
    b.add_argument("--json", action="store_true", help="print JSON")
    b.set_defaults(func=cmd_bench)
    b = bench.add_parser(
        "igtl",
        help="the OpenIGTLink bridge under load: poses at 30 Hz from a synthetic publisher, ten "
        "clients (one stalled); every message to every live client in order, RSS flat",
    )
    b.add_argument(
        "--duration-s",
        type=_positive,
        default=600,
        help="seconds of load (default: %(default)s)",
    )
    b.add_argument("--out", type=Path, default=None, help="directory for the bridge's log")
    b.add_argument("--json", action="store_true", help="print JSON")
    b.set_defaults(func=cmd_bench)
    b = bench.add_parser(
        "soak",
        help="many frames with faults mixed in: crashes, bad poses, "
        "memory (a daemon subprocess on a looped sim take)",
    )
    b.add_argument("--frames", type=int, default=10000, help="frames (default: %(default)s)")
    _add_detector(b, model=False)
    b.add_argument("--json", action="store_true", help="print JSON")
    b.set_defaults(func=cmd_bench)
    b = bench.add_parser(
        "robustness",
        help="every imaging variation axis (blur, light, sensor, ring and skin, depth artefacts) "
        "at 3-4 levels, plus the modes and a mixed row: recall, false poses, error p95, MDM and "
        "r95 coverage per cell (about 1 s per frame on 2 cores)",
    )
    b.add_argument(
        "--scenes", type=_positive, default=3, help="scenes per cell (default: %(default)s)"
    )
    b.add_argument(
        "--frames", type=_positive, default=4, help="captures per scene (default: %(default)s)"
    )
    b.add_argument(
        "--only", default=None, metavar="TEXT", help="only the cells whose name contains TEXT"
    )
    b.add_argument("--out", type=Path, default=None, help="directory for robustness.json and .png")
    b.add_argument("--json", action="store_true", help="print JSON")
    b.set_defaults(func=cmd_bench)
    b = bench.add_parser("latency", help="per-stage p50/p95/p99 per 1280x800 frame, 1 and 4 rings")
    b.add_argument("--frames", type=int, default=60, help="frames per scene (default: %(default)s)")
    _add_detector(b)
    b.add_argument("--json", action="store_true", help="print JSON instead of a table")
    b.set_defaults(func=cmd_bench)

    p = sub.add_parser(
        "run", help="run the daemon (what systemd starts)", description=cmd_run.__doc__
    )
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        help="TOML config (see systemd/ringlocd.example.toml); options below override",
    )
    p.add_argument(
        "--source", type=_source, default=None, help=f"camera URL (default {DEFAULT_SOURCE})"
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
    _add_detector(p, from_config=True)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser(
        "train-detector",
        help="train the learned detector on simulated images and export it as ONNX "
        "(needs the train extra: torch)",
        description=cmd_train_detector.__doc__,
    )
    p.add_argument("--out", type=Path, required=True, help="the .onnx file to write")
    p.add_argument("--images", type=int, default=None, help="simulated training images")
    p.add_argument("--epochs", type=int, default=None, help="passes over the images")
    p.add_argument("--seed", type=int, default=None, help="seed of the data and the weights")
    p.add_argument(
        "--extra-take",
        action="append",
        default=[],
        type=Path,
        metavar="DIR",
        help="a take with truth (from sim://, e.g. `record --keep-hard`) to add, repeatable",
    )
    p.add_argument(
        "--eval-images",
        type=int,
        default=None,
        help="held-out images measured after training for the model card (0: none)",
    )
    p.add_argument(
        "--calibration-images",
        type=int,
        default=None,
        help="validation images the score threshold is chosen on (0: a fixed 0.35)",
    )
    p.add_argument("--json", action="store_true", help="print the model card as JSON")
    p.set_defaults(func=cmd_train_detector)

    for name, func, text in (
        ("status", cmd_status, "health of a running daemon"),
        ("latency", cmd_latency, "latency of a running daemon"),
        ("mode", cmd_mode, "get or set a running daemon's mode"),
        ("watch", cmd_watch, "live view of a daemon's poses"),
    ):
        p = sub.add_parser(name, help=text, description=func.__doc__)
        p.add_argument(
            "--camera-id",
            default="*" if name == "watch" else "cam0",
            help="which daemon (default: %(default)s)",
        )
        p.add_argument(
            "--connect",
            action="append",
            default=None,
            metavar="ENDPOINT",
            help="Zenoh endpoint of the daemon or a router (default "
            "tcp/127.0.0.1:7447), repeatable",
        )
        p.add_argument(
            "--timeout",
            type=float,
            default=3.0 if name != "watch" else 10.0,
            help="seconds to wait for an answer (default: %(default)s)",
        )
        p.add_argument(
            "--zenoh-config",
            default="",
            metavar="FILE",
            help="a Zenoh JSON5 client config (TLS certificates, user/password); "
            "--connect still applies",
        )
        p.add_argument("--json", action="store_true", help="print JSON")
        if name == "mode":
            p.add_argument(
                "set_mode",
                nargs="?",
                choices=list(MODES),
                metavar="MODE",
                help=f"the mode to switch to: {', '.join(MODES)}",
            )
        if name == "watch":
            p.add_argument("--count", type=int, default=None, help="stop after N messages")
        p.set_defaults(func=func)

    p = sub.add_parser(
        "devices",
        help="list OAK cameras on USB (speed, permissions, ids)",
        description=cmd_devices.__doc__,
    )
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_devices)

    from ringlocd import check, phantom
    from ringlocd.service.igtl import bridge

    check.add_parser(sub, _source)
    phantom.add_parser(sub, _source)
    bridge.add_parser(sub)

    p = sub.add_parser(
        "schema", help="print the JSON Schema of a Zenoh message", description=cmd_schema.__doc__
    )
    p.add_argument("name", choices=["poses", "health", "latency", "mode"], help="which message")
    p.set_defaults(func=cmd_schema)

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
    except BrokenPipeError:  # `ringlocd locate | head`: the reader left; that is not an error
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    raise SystemExit(main())
