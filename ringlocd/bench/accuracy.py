"""``ringlocd bench accuracy``: repeatability and error against truth, refined vs traditional.

The suite renders static scenes on the simulator and captures each several times, as the paper's
Tables 1 and 2 capture one static ring 17 and 11 times. For every scene and both methods it reports
the paper's repeatability (per-axis sigma, mean straight-line distance from the mean position,
failures) and, which the paper does not, the error against ground truth.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ringlocd.bench.matching import AS_THE_DEVICE, match_in_reach, normal_error_deg, repeatability
from ringlocd.clock import VirtualClock
from ringlocd.drivers import camera_for_url
from ringlocd.modes import get_mode
from ringlocd.pipeline import METHODS, PipelineConfig, locate_pair
from ringlocd.pipeline.detect import Detector
from ringlocd.progress import Progress

TARGET_TILT_DEG = 35.0  # the targets hold for tilt up to this


@dataclass(frozen=True)
class Condition:
    """One static scene of the suite."""

    group: str
    distance_mm: float = 400.0
    tilt_deg: float = 15.0
    lux: float = 400.0
    rings: int = 2
    surround: bool = True
    distractors: int = 1
    mode: str = "static_balance"
    seed: int = 0

    @property
    def name(self) -> str:
        s = "s" if self.surround else "n"
        return (
            f"{self.group}: d{self.distance_mm:.0f} t{self.tilt_deg:.0f} l{self.lux:.0f} "
            f"r{self.rings}{s} x{self.distractors} {self.mode}"
        )

    def url(self) -> str:
        return (
            f"sim://?seed={self.seed}&rings={self.rings}&distance_mm={self.distance_mm}"
            f"&tilt_deg={self.tilt_deg}&lux={self.lux}&surround={int(self.surround)}"
            f"&distractors={self.distractors}&clock=virtual&{AS_THE_DEVICE}"
        )


def suite() -> list[Condition]:
    """Distance 300-600 mm, tilt 0-45, lux 130-750, 1-4 rings, with and without surround,
    distractor-only scenes and oneshot frames. Each condition has its own seed (body and layout).
    """
    c: list[Condition] = []
    c += [Condition("distance", distance_mm=d) for d in (300, 350, 400, 500, 600)]
    c += [Condition("tilt", tilt_deg=t) for t in (0, 10, 20, 30, 35)]
    c += [
        Condition("tilt45", tilt_deg=45, rings=3),
        Condition("tilt45", tilt_deg=45, surround=False, rings=3),
    ]
    c += [Condition("lux", lux=x) for x in (130, 750)]
    c += [Condition("rings", rings=1, distractors=0), Condition("rings", rings=4, distractors=2)]
    c += [Condition("surround", surround=False, tilt_deg=t) for t in (0, 20, 35)]
    c += [
        Condition("distractors", rings=0, distractors=4),
        Condition("distractors", rings=0, distractors=4, surround=False, tilt_deg=30),
    ]
    c += [Condition("oneshot", mode="oneshot", tilt_deg=t) for t in (0, 25)]
    c += [Condition("oneshot", mode="oneshot", distance_mm=550, tilt_deg=15)]
    c += [Condition("mode", mode=m) for m in ("static_quality", "dynamic_fast")]
    return [Condition(**{**asdict(x), "seed": 100 + i}) for i, x in enumerate(c)]


def _empty_method() -> dict[str, Any]:
    return {
        "truth_instances": 0,
        "beyond_reach": 0,
        "detected": 0,
        "false_positives": 0,
        "errors_mm": [],
        "normal_errors_deg": [],
        "tracks": [],
    }


def run_condition(
    cond: Condition, frames: int, detector: Detector | None, tick: Callable[[], None]
) -> dict[str, Any]:
    """Capture ``frames`` frames of one scene and locate them with both methods."""
    configs = {
        m: (
            PipelineConfig(method=m)
            if detector is None
            else PipelineConfig(method=m, detector=detector)
        )
        for m in METHODS
    }
    out = {m: _empty_method() for m in METHODS}
    positions: dict[str, list[list[list[float] | None]]] = {m: [] for m in METHODS}
    with camera_for_url(cond.url(), clock=VirtualClock()) as cam:
        intr = cam.intrinsics
        for _ in range(frames):
            gray, depth = cam.acquire(cond.mode)
            assert depth.truth is not None
            for m in METHODS:
                res = locate_pair(gray, depth, intr, configs[m])
                mt, truth, nearer = match_in_reach(
                    res.markers, depth.truth.markers, get_mode(cond.mode), intr
                )
                o = out[m]
                o["truth_instances"] += len(truth)
                o["beyond_reach"] += nearer
                o["false_positives"] += len(mt.false_positives)
                row: list[list[float] | None] = []
                for j, i in enumerate(mt.of_truth):
                    if i is None:
                        row.append(None)
                        continue
                    pose = res.markers[i]
                    o["detected"] += 1
                    err = np.subtract(pose.entry_point_mm, truth[j].entry_point_mm)
                    o["errors_mm"].append(float(np.linalg.norm(err)))
                    if pose.normal is not None:
                        o["normal_errors_deg"].append(
                            normal_error_deg(pose.normal, truth[j].normal)
                        )
                    row.append([float(v) for v in pose.entry_point_mm])
                positions[m].append(row)
            tick()
    for m in METHODS:
        out[m]["tracks"] = _tracks(positions[m])
    return {"condition": asdict(cond) | {"name": cond.name}, "methods": out}


def _tracks(rows: list[list[list[float] | None]]) -> list[dict[str, Any]]:
    """Per true ring: repeatability over the frames where it was found."""
    tracks = []
    for j in range(len(rows[0]) if rows else 0):
        found = np.array([r[j] for r in rows if r[j] is not None])
        failures = sum(1 for r in rows if r[j] is None)
        if len(found) >= 2:
            sigma, mean_dev = repeatability(found)
            tracks.append(
                {
                    "sigma_mm": [float(s) for s in sigma],
                    "mean_dev_mm": mean_dev,
                    "failures": failures,
                    "captures": len(rows),
                }
            )
        else:
            tracks.append(
                {"sigma_mm": None, "mean_dev_mm": None, "failures": failures, "captures": len(rows)}
            )
    return tracks


def _stats(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"mean": None, "p95": None, "max": None}
    a = np.array(values)
    return {"mean": float(a.mean()), "p95": float(np.percentile(a, 95)), "max": float(a.max())}


def summarise(
    results: list[dict[str, Any]], select: Callable[[dict[str, Any]], bool]
) -> dict[str, Any]:
    """Pool the conditions ``select`` picks, per method."""
    out: dict[str, Any] = {}
    for m in METHODS:
        truth = det = fp = failures = captures = beyond = 0
        errs: list[float] = []
        nerrs: list[float] = []
        sigmas: list[list[float]] = []
        devs: list[float] = []
        for r in results:
            if not select(r["condition"]):
                continue
            o = r["methods"][m]
            truth += o["truth_instances"]
            beyond += o.get("beyond_reach", 0)
            det += o["detected"]
            fp += o["false_positives"]
            errs += o["errors_mm"]
            nerrs += o["normal_errors_deg"]
            for t in o["tracks"]:
                failures += t["failures"]
                captures += t["captures"]
                if t["sigma_mm"] is not None:
                    sigmas.append(t["sigma_mm"])
                    devs.append(t["mean_dev_mm"])
        sig = np.array(sigmas) if sigmas else np.zeros((0, 3))
        out[m] = {
            "truth_instances": truth,
            "beyond_reach": beyond,
            "detected": det,
            "false_positives": fp,
            "recall": det / truth if truth else None,
            "failures": failures,
            "captures": captures,
            "sigma_mm_rms": [float(np.sqrt(np.mean(sig[:, k] ** 2))) for k in range(3)]
            if len(sig)
            else None,
            "sigma_mm_max": [float(sig[:, k].max()) for k in range(3)] if len(sig) else None,
            "mean_dev_mm": float(np.mean(devs)) if devs else None,
            "error_mm": _stats(errs),
            "normal_error_deg": _stats(nerrs),
        }
    return out


def in_targets(c: dict[str, Any]) -> bool:
    """The conditions the issue's targets speak of: rings present, tilt up to 35 degrees."""
    return bool(c["rings"] > 0 and c["tilt_deg"] <= TARGET_TILT_DEG)


def run(
    frames: int,
    out_dir: Path | None,
    detector: Detector | None = None,
    progress: bool = True,
    conditions: list[Condition] | None = None,
) -> dict[str, Any]:
    """Run the whole suite; write results.json and plots into ``out_dir`` when given."""
    conds = conditions if conditions is not None else suite()
    bar = Progress(len(conds) * frames, "bench accuracy", enabled=progress)
    results = [run_condition(c, frames, detector, bar.update) for c in conds]
    report = {
        "frames_per_scene": frames,
        "detector": (detector.name if detector is not None else "default"),
        "conditions": results,
        "summary": {
            "targets (tilt <= 35)": summarise(results, in_targets),
            "tilt 45": summarise(results, lambda c: c["rings"] > 0 and c["tilt_deg"] > 40),
            "distractor-only": summarise(results, lambda c: c["rings"] == 0),
            "oneshot": summarise(results, lambda c: c["mode"] == "oneshot"),
        },
    }
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "accuracy.json").write_text(json.dumps(report, indent=1))
        from ringlocd.bench.plots import accuracy_plots

        report["plots"] = accuracy_plots(results, out_dir)
    return report
