"""``ringlocd bench daemon``: end-to-end latency to a subscriber, and the daemon's memory over time.

The daemon runs as a subprocess on recorded simulator takes replayed in a loop (rendering 10 000
fresh sim frames would take over an hour): first at the take's recorded pace, one frame at a time
as in service, for the latency figure; then as fast as it can process, for memory over many frames
(and latency under full load, where replay's PNG decoding competes for the two cores). A Zenoh
subscriber in this process measures, for every ``poses`` message, the time from the depth frame
reaching the daemon (``stamps_ns.ready``) to the message arriving here; both read the same
CLOCK_REALTIME. The daemon's RSS is read from /proc every second.
"""

from __future__ import annotations

import contextlib
import json
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ringlocd.clock import VirtualClock
from ringlocd.drivers import camera_for_url
from ringlocd.pipeline.detect import DEFAULT_DETECTOR
from ringlocd.progress import Progress
from ringlocd.recording import TakeWriter

TAKE_URL = "sim://?seed=41&rings=2&distractors=1&tilt_deg=15&clock=virtual"
TAKE_FRAMES = 12
WARMUP_FRAMES = 200  # RSS before this counts as start-up, not growth
STOP_WAIT_S = 30.0  # after SIGTERM, before the bench aborts the daemon (its exit code is then -6)
DUMP_WAIT_S = 5.0  # after SIGABRT (faulthandler writes every thread's stack to the log), before -9


def rss_mb(pid: int) -> float:
    """The resident memory of process ``pid`` in MB (from /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def record_take(root: Path, mode: str, frames: int) -> None:
    """Write a take of ``frames`` acquisitions of the bench scene in ``mode`` to ``root``."""
    with (
        camera_for_url(TAKE_URL, clock=VirtualClock()) as cam,
        TakeWriter(root, cam.intrinsics, "bench") as writer,
    ):
        for i in range(frames):
            gray, depth = cam.acquire(mode)
            writer.write(i, gray, depth)


@dataclass
class DaemonRun:
    """What one daemon subprocess did while a bench drove it."""

    messages: int
    rss: list[tuple[int, float]]  # (messages so far, daemon RSS in MB), about once a second
    crashed: bool  # it exited before the bench stopped it
    exit_code: int | None
    stop_s: float  # SIGTERM to exit
    log: str
    health: dict[str, Any]  # its last health reply


def drive(
    source: str,
    frames: int,
    on_message: Callable[[dict[str, Any], int], None],
    label: str,
    progress: bool,
    timeout_s: float,
    log_path: Path,
    detector: str = DEFAULT_DETECTOR,
    beside: Callable[[int], contextlib.AbstractContextManager[Any]] | None = None,
) -> DaemonRun:
    """Run ``ringlocd run`` on ``source`` until ``frames`` poses messages arrived; each goes to
    ``on_message(msg, arrival_ns)`` on a Zenoh thread. The daemon's log goes to ``log_path``: an
    undrained pipe fills up and blocks the daemon's writes. ``beside(port)`` is entered while the
    daemon (on Zenoh ``port``) runs: another process that follows it, such as ``ringlocd igtl``.
    """
    from ringlocd.service.zenoh_io import open_local_client  # zenoh: lazily

    log_file = log_path.open("w")
    proc, port = _start(source, detector, log_file)
    count = [0]
    done = threading.Event()

    def on_sample(sample: Any) -> None:  # a Zenoh thread: hand over and return
        now = time.time_ns()
        on_message(json.loads(sample.payload.to_bytes()), now)
        count[0] += 1
        if count[0] >= frames:
            done.set()

    rss: list[tuple[int, float]] = []
    bar = Progress(frames, label, enabled=progress)
    session = None
    health: dict[str, Any] = {}
    try:
        session = open_local_client(port, 60.0, lambda: proc.poll() is None)
        sub = session.declare_subscriber("ringloc/bench/poses", on_sample)
        t_end = time.monotonic() + timeout_s
        with beside(port) if beside is not None else contextlib.nullcontext():
            while True:
                finished = done.wait(1.0)
                rss.append((count[0], rss_mb(proc.pid)))
                bar.update(count[0] - bar.done)
                if finished or time.monotonic() > t_end or proc.poll() is not None:
                    break
        sub.undeclare()
        for reply in session.get("ringloc/bench/health", timeout=3.0):
            if reply.ok is not None:
                health = json.loads(reply.ok.payload.to_bytes())
    finally:
        if session is not None:
            session.close()
        crashed = proc.poll() is not None
        stop_s = _stop(proc)
        log_file.close()
    return DaemonRun(
        count[0], rss, crashed, proc.returncode, round(stop_s, 3), log_path.read_text(), health
    )


def _start(source: str, detector: str, log: Any) -> tuple[subprocess.Popen[str], int]:
    """``ringlocd run`` on ``source`` as camera ``bench``, its log to ``log``: (process, port)."""
    from ringlocd.service.zenoh_io import free_local_port

    port = free_local_port()
    cmd = [sys.executable, "-m", "ringlocd", "run", "--camera-id", "bench", "--source", source,
           "--listen", f"tcp/127.0.0.1:{port}", "--detector", detector]  # fmt: skip
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=log, text=True), port


def _stop(proc: subprocess.Popen[str]) -> float:
    """SIGTERM, then the seconds until it exited. A daemon still up after STOP_WAIT_S gets
    SIGABRT, so that its faulthandler writes where every thread hung into the log, and is killed
    DUMP_WAIT_S later if even that did not end it."""
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    try:
        # Generous: the stop time is reported (stop_s); a kill would hide what went slow.
        proc.wait(timeout=STOP_WAIT_S)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGABRT)
        try:
            proc.wait(timeout=DUMP_WAIT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return time.monotonic() - t0


def rss_summary(rss: list[tuple[int, float]]) -> dict[str, float | None]:
    """RSS after warm-up, at the end, its maximum, and the slope per 1000 frames."""
    steady = [(n, m) for n, m in rss if n >= WARMUP_FRAMES] or rss
    ns, mbs = np.array([n for n, _ in steady], float), np.array([m for _, m in steady])
    slope = float(np.polyfit(ns, mbs, 1)[0] * 1000) if len(ns) > 2 and np.ptp(ns) > 0 else 0.0
    return {
        "after_warmup": float(mbs[0]) if len(mbs) else None,
        "end": float(mbs[-1]) if len(mbs) else None,
        "max": float(max(m for _, m in rss)) if rss else None,
        "slope_mb_per_1000_frames": slope,
    }


def _measure(
    take: Path,
    pace: str,
    frames: int,
    label: str,
    progress: bool,
    timeout_s: float,
    detector: str,
    igtl: bool = False,
) -> dict[str, Any]:
    """End-to-end latencies and RSS of a daemon on ``take``; with ``igtl``, also to an
    OpenIGTLink client of ``ringlocd igtl`` beside it."""
    latencies: list[float] = []
    by_stamp: list[tuple[int, int, int]] = []  # (depth stamp, ready, Zenoh arrival)
    listeners: list[Any] = []

    def on_message(msg: dict[str, Any], arrival_ns: int) -> None:
        latencies.append((arrival_ns - msg["stamps_ns"]["ready"]) / 1e6)
        by_stamp.append((msg["stamps_ns"]["depth"], msg["stamps_ns"]["ready"], arrival_ns))

    @contextlib.contextmanager
    def with_bridge(port: int) -> Iterator[None]:
        from ringlocd.bench import igtl as bench_igtl

        with bench_igtl.bridge(port, "bench", take.parent / "igtl.log") as (_, igtl_port):
            listeners.append(bench_igtl.Listener(igtl_port).start())
            yield
            listeners[0].stop()

    r = drive(
        f"replay://{take}?loop=1&pace={pace}",
        frames,
        on_message,
        label,
        progress,
        timeout_s,
        take.parent / f"{take.name}.log",
        detector,
        beside=with_bridge if igtl else None,
    )
    lat = np.array(latencies[:frames]) if latencies else np.array([np.nan])
    extra: dict[str, Any] = {}
    if listeners:
        from ringlocd.bench.igtl import latency_beside

        extra["igtl"] = latency_beside(by_stamp, listeners[0].arrivals)
    return extra | {
        "frames": len(latencies[:frames]),
        "exit_code": r.exit_code,
        "stop_s": r.stop_s,
        "end_to_end_ms": {
            "p50": float(np.percentile(lat, 50)),
            "p95": float(np.percentile(lat, 95)),
            "p99": float(np.percentile(lat, 99)),
            "max": float(np.max(lat)),
        },
        "rss_series": r.rss,
    }


def run(
    frames: int,
    out_dir: Path | None = None,
    progress: bool = True,
    paced_frames: int = 240,
    timeout_s: float = 3600.0,
    detector: str = DEFAULT_DETECTOR,
) -> dict[str, Any]:
    """Two runs: a take at its recorded pace (latency as deployed: one frame at a time), then
    the same daemon flat out for ``frames`` frames (memory, and latency under full load).
    """
    with tempfile.TemporaryDirectory() as tmp:
        paced_take, fast_take = Path(tmp) / "oneshot", Path(tmp) / "static"
        record_take(paced_take, "oneshot", TAKE_FRAMES)  # 0.25 s apart: 4 frames a second
        record_take(fast_take, "static_balance", TAKE_FRAMES)
        paced = _measure(
            paced_take,
            "recorded",
            paced_frames,
            "bench daemon (paced)",
            progress,
            timeout_s,
            detector,
            igtl=True,
        )
        fast = _measure(
            fast_take, "fast", frames, "bench daemon (flat out)", progress, timeout_s, detector
        )
    rss = fast["rss_series"]
    report = {
        "detector": detector,
        "paced": {k: v for k, v in paced.items() if k != "rss_series"},
        "flat_out": {k: v for k, v in fast.items() if k != "rss_series"},
        "rss_mb": rss_summary(rss),
        "rss_series": rss,
    }
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "daemon.json").write_text(json.dumps(report, indent=1))
        report["plots"] = _plot(rss, out_dir)
    return report


def _plot(rss: list[tuple[int, float]], out_dir: Path) -> list[str]:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot([n for n, _ in rss], [m for _, m in rss])
    ax.set(xlabel="frames published", ylabel="daemon RSS [MB]", title="ringlocd memory over time")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    path = out_dir / "daemon_rss.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [str(path)]


def text(report: dict[str, Any]) -> str:
    """Readable summary with the issue's targets."""
    lines = []
    for name, part in (
        ("paced (recorded pace, 4 fps)", report["paced"]),
        ("flat out (as fast as it can)", report["flat_out"]),
    ):
        e = part["end_to_end_ms"]
        lines.append(
            f"  {name:<30} {part['frames']:>6} frames  end-to-end p50 {e['p50']:5.1f}  "
            f"p95 {e['p95']:5.1f}  p99 {e['p99']:5.1f}  max {e['max']:5.1f} ms   "
            f"SIGTERM -> exit {part['exit_code']} in {part['stop_s']:.2f} s"
        )
    p99 = report["paced"]["end_to_end_ms"]["p99"]
    r = report["rss_mb"]
    lines.insert(0, "bench daemon: depth frame ready in the daemon -> poses message received")
    lines.append(f"  target p99 <= 50 ms (paced): {'ok' if p99 <= 50 else 'NO'}")
    ig = report["paced"].get("igtl")
    if ig:
        e, a = ig["end_to_end_ms"], ig["bridge_adds_ms"]
        lines.append(
            f"  OpenIGTLink client via ringlocd igtl (paced), {ig['frames']} frames: end-to-end "
            f"p50 {e['p50']:5.1f}  p99 {e['p99']:5.1f} ms (target <= 55: "
            f"{'ok' if e['p99'] <= 55 else 'NO'}); the bridge adds p50 {a['p50']:.2f}  p99 "
            f"{a['p99']:.2f} ms (target <= 3: {'ok' if a['p99'] <= 3 else 'NO'})"
        )
    lines.append(
        f"  RSS after warm-up {r['after_warmup']:.0f} MB, end {r['end']:.0f} MB, max "
        f"{r['max']:.0f} MB, slope {r['slope_mb_per_1000_frames']:+.2f} MB per 1000 "
        f"frames (target <= 400 MB and flat): {'ok' if (r['max'] or 0) <= 400 else 'NO'}"
    )
    if report.get("plots"):
        lines.append("  plot: " + ", ".join(report["plots"]))
    return "\n".join(lines)
