"""``ringlocd bench soak``: many frames with faults mixed in; crashes, bad poses and memory.

The daemon runs as a subprocess on a recorded sim take replayed in a loop as fast as it can
process, with every fault the sources can inject: corrupt frames (all-zero depth, wrong size,
saturated gray, in turn) and periodic USB disconnects. Every published pose is checked against the
take's ground truth; one farther than BAD_POSE_MM from every true ring is a bad pose.
"""

from __future__ import annotations

import json
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from ringlocd.bench.daemon import _free_port, _open_client, _record, _rss_mb
from ringlocd.progress import Progress
from ringlocd.recording import Take

BAD_POSE_MM = 1.0
FAULTS = "corrupt_every=9&disconnect_after=1500&disconnect_for_s=1"


def run(frames: int, progress: bool = True, timeout_s: float = 3600.0) -> dict[str, Any]:
    """Publish ``frames`` frames under faults; report crashes, bad poses, faults and RSS."""
    import signal
    import subprocess
    import sys

    with tempfile.TemporaryDirectory() as tmp:
        take_dir = Path(tmp) / "take"
        _record(take_dir, "static_balance", 12)
        take = Take(take_dir)
        truth = {i: np.array([m.entry_point_mm for m in t.markers]) for i, t in take.truth.items()}
        n_take = len(take)
        port = _free_port()
        log_path = Path(tmp) / "daemon.log"
        log_file = log_path.open("w")
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "ringlocd",
                "run",
                "--camera-id",
                "soak",
                "--listen",
                f"tcp/127.0.0.1:{port}",
                "--source",
                f"replay://{take_dir}?loop=1&pace=fast&{FAULTS}",
            ],
            # The log goes to a file: an undrained pipe fills up and blocks the daemon's writes.
            stdout=subprocess.DEVNULL,
            stderr=log_file,
            text=True,
        )
        lock = threading.Lock()
        stats = {"messages": 0, "poses": 0, "bad_poses": 0}
        worst = [0.0]
        done = threading.Event()

        def on_sample(sample: Any) -> None:
            msg = json.loads(sample.payload.to_bytes())
            ref = truth[msg["seq"] % n_take]
            with lock:
                stats["messages"] += 1
                for m in msg["markers"]:
                    err = float(np.min(np.linalg.norm(ref - np.array(m["entry_point_mm"]), axis=1)))
                    stats["poses"] += 1
                    worst[0] = max(worst[0], err)
                    if err > BAD_POSE_MM:
                        stats["bad_poses"] += 1
                if stats["messages"] >= frames:
                    done.set()

        rss: list[tuple[int, float]] = []
        bar = Progress(frames, "bench soak", enabled=progress)
        session = None
        health: dict[str, Any] = {}
        try:
            session = _open_client(port, proc)
            sub = session.declare_subscriber("ringloc/soak/poses", on_sample)
            t_end = time.monotonic() + timeout_s
            while not done.wait(1.0) and time.monotonic() < t_end and proc.poll() is None:
                with lock:
                    n = stats["messages"]
                rss.append((n, _rss_mb(proc.pid)))
                bar.update(n - bar.done)
            for reply in session.get("ringloc/soak/health", timeout=3.0):
                if reply.ok is not None:
                    health = json.loads(reply.ok.payload.to_bytes())
            sub.undeclare()
        finally:
            if session is not None:
                session.close()
            crashed = proc.poll() is not None
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            log_file.close()
            err = log_path.read_text()
    steady = [m for n, m in rss if n >= 200] or [m for _, m in rss]
    ns = np.array([n for n, _ in rss if n >= 200], float)
    slope = float(np.polyfit(ns, steady, 1)[0] * 1000) if len(ns) > 2 and np.ptp(ns) > 0 else 0.0
    return {
        "frames": stats["messages"],
        "poses": stats["poses"],
        "bad_poses": stats["bad_poses"],
        "worst_pose_error_mm": worst[0],
        "crashed": crashed,
        "exit_code": proc.returncode,
        "tracebacks": err.count("Traceback"),
        "faults": health.get("faults", {}),
        "health_frames": health.get("frames", {}),
        "rss_mb": {
            "start": steady[0] if steady else None,
            "end": steady[-1] if steady else None,
            "max": max(steady) if steady else None,
            "slope_mb_per_1000_frames": slope,
        },
    }


def text(r: dict[str, Any]) -> str:
    """Readable summary against the issue's targets."""
    rs = r["rss_mb"]
    return "\n".join(
        [
            f"bench soak: {r['frames']} frames published with faults ({FAULTS})",
            f"  crashes: {int(r['crashed'])} (exit {r['exit_code']} after SIGTERM, "
            f"{r['tracebacks']} tracebacks in the log)",
            f"  poses: {r['poses']}, bad (> {BAD_POSE_MM} mm from truth): {r['bad_poses']}, "
            f"worst {r['worst_pose_error_mm']:.3f} mm",
            f"  faults seen by health: {json.dumps(r['faults'])}",
            f"  frames: {json.dumps(r['health_frames'])}",
            f"  RSS {rs['start']:.0f} -> {rs['end']:.0f} MB (max {rs['max']:.0f}), slope "
            f"{rs['slope_mb_per_1000_frames']:+.2f} MB per 1000 frames",
        ]
    )
