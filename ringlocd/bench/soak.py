"""``ringlocd bench soak``: many frames with faults mixed in; crashes, bad poses and memory.

The daemon runs as a subprocess on a recorded sim take replayed in a loop as fast as it can
process, with every fault the sources can inject: corrupt frames (all-zero depth, wrong size,
saturated gray, in turn) and periodic USB disconnects. Every published pose is checked against the
take's ground truth; one farther than BAD_POSE_MM from every true ring is a bad pose.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from ringlocd.bench.daemon import drive, record_take, rss_summary
from ringlocd.pipeline.detect import DEFAULT_DETECTOR
from ringlocd.recording import Take

BAD_POSE_MM = 1.0
FAULTS = "corrupt_every=9&disconnect_after=1500&disconnect_for_s=1"


def run(
    frames: int,
    progress: bool = True,
    timeout_s: float = 3600.0,
    detector: str = DEFAULT_DETECTOR,
) -> dict[str, Any]:
    """Publish ``frames`` frames under faults; report crashes, bad poses, faults and RSS."""
    with tempfile.TemporaryDirectory() as tmp:
        take_dir = Path(tmp) / "take"
        record_take(take_dir, "static_balance", 12)
        take = Take(take_dir)
        truth = {i: np.array([m.entry_point_mm for m in t.markers]) for i, t in take.truth.items()}
        stats = {"poses": 0, "bad_poses": 0}
        worst = [0.0]

        def on_message(msg: dict[str, Any], _: int) -> None:
            ref = truth[msg["seq"] % len(take)]
            for m in msg["markers"]:
                err = float(np.min(np.linalg.norm(ref - np.array(m["entry_point_mm"]), axis=1)))
                stats["poses"] += 1
                worst[0] = max(worst[0], err)
                if err > BAD_POSE_MM:
                    stats["bad_poses"] += 1

        r = drive(
            f"replay://{take_dir}?loop=1&pace=fast&{FAULTS}",
            frames,
            on_message,
            "bench soak",
            progress,
            timeout_s,
            Path(tmp) / "daemon.log",
            detector,
        )
    rss = rss_summary(r.rss)
    return {
        "detector": detector,
        "frames": r.messages,
        "poses": stats["poses"],
        "bad_poses": stats["bad_poses"],
        "worst_pose_error_mm": worst[0],
        "crashed": r.crashed,
        "exit_code": r.exit_code,
        "stop_s": r.stop_s,
        # Where it hung or what it said last, when it did not stop cleanly.
        "log_tail": r.log[-6000:] if r.exit_code != 0 else "",
        "tracebacks": r.log.count("Traceback"),
        "faults": r.health.get("faults", {}),
        "health_frames": r.health.get("frames", {}),
        "rss_mb": {
            "start": rss["after_warmup"],
            "end": rss["end"],
            "max": rss["max"],
            "slope_mb_per_1000_frames": rss["slope_mb_per_1000_frames"],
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
