"""``ringlocd bench latency``: per-stage time of the pipeline per 1280x800 frame."""

from __future__ import annotations

import contextlib
from concurrent.futures import Executor, ThreadPoolExecutor
from typing import Any

import numpy as np

from ringlocd.bench.matching import AS_THE_DEVICE
from ringlocd.clock import VirtualClock
from ringlocd.drivers import camera_for_url
from ringlocd.pipeline import PipelineConfig, locate_pair
from ringlocd.pipeline.detect import Detector
from ringlocd.pipeline.workers import ring_processes
from ringlocd.progress import Progress

SCENES = {
    "1 ring": f"sim://?seed=11&rings=1&tilt_deg=15&clock=virtual&{AS_THE_DEVICE}",
    "4 rings": f"sim://?seed=12&rings=4&tilt_deg=15&clock=virtual&{AS_THE_DEVICE}",
}
CAPTURES = 4  # distinct captures per scene; the frames cycle through them


def run(
    frames: int,
    detector: Detector | None = None,
    progress: bool = True,
    workers: int = 1,
    processes: int = 0,
) -> dict[str, Any]:
    """Time ``frames`` pipeline runs per scene; report p50/p95/p99/max per stage.

    Each frame runs on a pool of ``workers`` threads beside the calling one, and its rings on
    ``processes`` worker processes where that is not 0, as the daemon's ``[pipeline] workers``
    and ``processes`` do.
    """
    with contextlib.ExitStack() as stack:
        pool = stack.enter_context(ThreadPoolExecutor(workers, thread_name_prefix="pipeline"))
        rings = stack.enter_context(ring_processes(processes)) if processes else None
        scenes, width, height, name = _timed_scenes(frames, detector, progress, pool, rings)
    return {
        "frames": frames,
        "workers": workers,
        "processes": processes,
        "width": width,
        "height": height,
        "detector": name,
        "scenes": scenes,
    }


def _timed_scenes(
    frames: int,
    detector: Detector | None,
    progress: bool,
    pool: Executor,
    rings: Executor | None,
) -> tuple[dict[str, Any], int, int, str]:
    config = PipelineConfig() if detector is None else PipelineConfig(detector=detector)
    bar = Progress(frames * len(SCENES), "bench latency", enabled=progress)
    scenes: dict[str, Any] = {}
    width = height = 0
    for name, url in SCENES.items():
        with camera_for_url(url, clock=VirtualClock()) as cam:
            intr = cam.intrinsics
            width, height = intr.width, intr.height
            pairs = [cam.acquire("static_balance") for _ in range(CAPTURES)]
        locate_pair(*pairs[0], intr, config, executor=pool, ring_executor=rings)  # warm caches
        laps: dict[str, list[float]] = {}
        for i in range(frames):
            gray, depth = pairs[i % CAPTURES]
            res = locate_pair(gray, depth, intr, config, executor=pool, ring_executor=rings)
            for stage, ms in res.latency_ms.items():
                laps.setdefault(stage, []).append(ms)
            bar.update()
        scenes[name] = {
            s: {
                "p50": float(np.percentile(v, 50)),
                "p95": float(np.percentile(v, 95)),
                "p99": float(np.percentile(v, 99)),
                "max": float(np.max(v)),
            }
            for s, v in laps.items()
        }
    return scenes, width, height, config.detector.name
