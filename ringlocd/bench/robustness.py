"""``ringlocd bench robustness``: the pipeline across the space of plausible images (issue 11).

One cell per level of every variation axis (drivers/sim/variation.py, ``AXES``; in
``static_balance``, but in oneshot for the projector's dots, which only it shows), one per quality
mode family, a nominal cell and a "mixed" cell with every axis drawn at random per scene. Every
cell holds ``scenes`` static scenes at random distance (300-600 mm) and tilt (0-45 deg), with three
rings and a look-alike (sticker or electrode), each captured ``frames`` times. Rings nearer
than the mode's stereo search reaches (347 mm in 800P: bench.matching.match_in_reach) give no
depth on the device, so they are counted apart (``beyond_reach``), not as misses. Per cell: recall,
false poses, entry error p95, MDM (the paper's mean deviation from the mean, split at 450 mm),
and the coverage of the stated ``r95_mm`` (the share of true errors inside it).

Coverage says whether the stated uncertainty holds, not where it fails. So each cell also gives
the entry error's component along the line of sight: its mean (a bias toward the camera is
negative) and the rms of its z-score against the stated covariance's sigma on that line (1 where
that sigma is right, above 1 where it is understated). The depth sets that component; the gray
edges set the other two.

The captures of a scene follow one another as in the daemon: with auto exposure (its default),
each asks for the exposure the previous one's rings called for (ringlocd/exposure.py), from 1.0 at
the first, so a scene too bright or too dim for the mode loses its first capture or two, as a
daemon does after it starts or the scene changes. ``--fixed-exposure`` keeps every capture at 1.0.
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlencode

import numpy as np

from ringlocd.bench.matching import AS_THE_DEVICE, match_in_reach, repeatability, share_interval
from ringlocd.clock import VirtualClock
from ringlocd.drivers import camera_for_url
from ringlocd.drivers.sim.variation import (
    AXES,
    draw,
    draw_later,
    draw_layout,
    draw_stereo,
    shows_in,
)
from ringlocd.exposure import next_exposure
from ringlocd.modes import get_mode
from ringlocd.pipeline import locate_pair
from ringlocd.progress import Progress

NEAR_MM = 450.0  # the MDM target changes here
COVERAGE = (0.90, 0.99)  # the share of true errors inside the stated r95 that is honest
TARGETS: dict[str, Any] = {
    "recall": 0.99,
    "false_positives": 0,
    "err_p95_mm": 0.5,
    "mdm_near_mm": 0.07,
    "mdm_far_mm": 0.12,
    "coverage": COVERAGE,
}
MODES = ("static_balance", "dynamic_fast", "oneshot")


@dataclass(frozen=True)
class Cell:
    """One row of the matrix: an axis at one level (or a mode, nominal, or mixed)."""

    axis: str
    level: Any

    @property
    def name(self) -> str:
        return f"{self.axis}={self.level}"


def cells() -> list[Cell]:
    """Nominal, every axis level, the mode families, and mixed."""
    out = [Cell("nominal", "-")]
    out += [Cell(axis, level) for axis, levels in AXES.items() for level in levels]
    out += [Cell("mode", m) for m in MODES]
    out.append(Cell("mixed", "random"))
    return out


def scene_url(cell: Cell, k: int) -> tuple[str, str, float]:
    """The sim URL, mode and distance of scene ``k`` of ``cell`` (deterministic)."""
    seed = zlib.crc32(f"{cell.name}/{k}".encode()) & 0x7FFFFFFF
    rng = np.random.default_rng(seed)
    distance = round(float(rng.uniform(300.0, 600.0)), 1)
    params: dict[str, Any] = {
        "seed": seed,
        "rings": 3,
        "distractors": 1,
        "distance_mm": distance,
        "tilt_deg": round(float(rng.uniform(0.0, 45.0)), 1),
        "lux": round(float(rng.uniform(130.0, 750.0)), 0),
        "surround": int(rng.random() < 0.7),
        "clock": "virtual",
    }
    mode = "static_balance"
    if cell.axis == "mixed":
        params.update(draw(rng))
        mode = str(rng.choice(MODES))
        params["stereo"] = draw_stereo(rng)
        params.update(draw_later(rng))
        params.update(draw_layout(rng))
    elif cell.axis == "mode":
        mode = str(cell.level)
    elif cell.axis != "nominal":
        params[cell.axis] = cell.level
        mode = shows_in(cell.axis) or mode  # the projector's dots show only in oneshot
    return "sim://?" + urlencode(params) + "&" + AS_THE_DEVICE, mode, distance


def run_scene(task: tuple[Cell, int, int, bool]) -> dict[str, Any]:
    """Capture one scene ``frames`` times and score every frame against its truth."""
    cell, k, frames, auto_exposure = task
    url, mode, distance = scene_url(cell, k)
    truth_n = detected = fps = beyond = 0
    errors: list[float] = []
    along: list[float] = []
    along_z: list[float] = []
    inside = 0
    tracks: dict[int, list[tuple[float, float, float]]] = {}
    reasons: dict[str, int] = {}
    exposures: list[float] = []
    asked = 1.0
    with camera_for_url(url, clock=VirtualClock()) as cam:
        for _ in range(frames):
            gray, depth = cam.acquire(mode)
            assert depth.truth is not None
            res = locate_pair(gray, depth, cam.intrinsics)
            exposures.append(gray.exposure)
            if auto_exposure:
                asked = cam.set_exposure(next_exposure(gray, res, asked))
            m, truth, nearer = match_in_reach(
                res.markers, depth.truth.markers, get_mode(mode), cam.intrinsics
            )
            beyond += nearer
            truth_n += len(truth)
            fps += len(m.false_positives)
            for r in res.rejected:
                key = reason_key(r.reason)
                reasons[key] = reasons.get(key, 0) + 1
            for j, i in enumerate(m.of_truth):
                if i is None:
                    continue
                pose = res.markers[i]
                detected += 1
                err = float(
                    np.linalg.norm(np.subtract(pose.entry_point_mm, truth[j].entry_point_mm))
                )
                errors.append(err)
                inside += int(pose.r95_mm is not None and err <= pose.r95_mm)
                a, z = _along_ray(pose.entry_point_mm, truth[j].entry_point_mm, pose.cov_mm2)
                along.append(a)
                if z is not None:
                    along_z.append(z)
                tracks.setdefault(j, []).append(pose.entry_point_mm)
    mdms = [repeatability(np.array(t))[1] for t in tracks.values() if len(t) >= 2]
    return {
        "cell": cell.name,
        "url": url,
        "mode": mode,
        "distance_mm": distance,
        "truth": truth_n,
        "beyond_reach": beyond,
        "detected": detected,
        "false_positives": fps,
        "errors_mm": errors,
        "along_mm": along,
        "along_z": along_z,
        "inside_r95": inside,
        "mdm_mm": mdms,
        "rejections": reasons,
        "exposures": exposures,
    }


def reason_key(reason: str) -> str:
    """A rejection's kind, to count alike: its first three words before any colon, and none
    from the first that holds a figure on ("height 0.19 mm from skin ..." is "height")."""
    words = reason.split(":")[0].split(" ")[0:3]
    figure = [i for i, w in enumerate(words) if any(c.isdigit() for c in w)]
    return " ".join(words[: max(figure[0] if figure else 3, 1)])


def _along_ray(
    pose: tuple[float, float, float],
    truth: tuple[float, float, float],
    cov: tuple[tuple[float, float, float], ...] | None,
) -> tuple[float, float | None]:
    """The error's component along the line of sight to the true point (mm, negative toward the
    camera), and its z-score against the stated covariance's sigma on that line (None without
    one)."""
    ray = np.asarray(truth, dtype=float) / np.linalg.norm(truth)
    a = float(np.subtract(pose, truth) @ ray)
    if cov is None:
        return a, None
    sd = float(np.sqrt(max(ray @ np.asarray(cov, dtype=float) @ ray, 1e-12)))
    return a, a / sd


def _summary(scenes: list[dict[str, Any]]) -> dict[str, Any]:
    truth = sum(s["truth"] for s in scenes)
    det = sum(s["detected"] for s in scenes)
    inside = sum(s["inside_r95"] for s in scenes)
    errs = [e for s in scenes for e in s["errors_mm"]]
    along = [a for s in scenes for a in s.get("along_mm", [])]
    along_z = np.array([z for s in scenes for z in s.get("along_z", [])])
    near = [m for s in scenes if s["distance_mm"] <= NEAR_MM for m in s["mdm_mm"]]
    far = [m for s in scenes if s["distance_mm"] > NEAR_MM for m in s["mdm_mm"]]
    reasons: dict[str, int] = {}
    for s in scenes:
        for r, n in s["rejections"].items():
            reasons[r] = reasons.get(r, 0) + n
    out = {
        "truth": truth,
        "beyond_reach": sum(s.get("beyond_reach", 0) for s in scenes),
        "recall": det / truth if truth else None,
        "false_positives": sum(s["false_positives"] for s in scenes),
        "err_p95_mm": float(np.percentile(errs, 95)) if errs else None,
        "mdm_near_mm": float(np.mean(near)) if near else None,
        "mdm_far_mm": float(np.mean(far)) if far else None,
        "coverage": inside / det if det else None,
        "coverage_ci": share_interval(inside, det) if det else None,
        "along_bias_mm": float(np.mean(along)) if along else None,
        "along_z_rms": float(np.sqrt(np.mean(along_z**2))) if len(along_z) else None,
        "rejections": dict(sorted(reasons.items(), key=lambda kv: -kv[1])),
    }
    out["pass"] = _passes(out)
    return out


def _passes(c: dict[str, Any]) -> dict[str, bool | None]:
    def le(v: float | None, t: float) -> bool | None:
        return None if v is None else v <= t

    ci = c["coverage_ci"]
    lo, hi = COVERAGE
    return {
        "recall": None if c["recall"] is None else c["recall"] >= TARGETS["recall"],
        "false_positives": c["false_positives"] == 0,
        "err_p95_mm": le(c["err_p95_mm"], TARGETS["err_p95_mm"]),
        "mdm_near_mm": le(c["mdm_near_mm"], TARGETS["mdm_near_mm"]),
        "mdm_far_mm": le(c["mdm_far_mm"], TARGETS["mdm_far_mm"]),
        # Short only where the coverage's 95 % interval misses the band: a few poses cannot
        # show more (matching.share_interval).
        "coverage": None if ci is None else ci[1] >= lo and ci[0] <= hi,
    }


def _tasks(
    selected: list[Cell], scenes: int, frames: int, auto_exposure: bool
) -> Iterator[tuple[Cell, int, int, bool]]:
    for c in selected:
        for k in range(scenes):
            yield (c, k, frames, auto_exposure)


def run(
    scenes: int = 3,
    frames: int = 4,
    out_dir: Path | None = None,
    progress: bool = True,
    only: str | None = None,
    workers: int = 2,
    auto_exposure: bool = True,
) -> dict[str, Any]:
    """Run the matrix (or the cells whose name contains ``only``); write JSON and a heatmap."""
    selected = [c for c in cells() if only is None or only in c.name]
    tasks = list(_tasks(selected, scenes, frames, auto_exposure))
    bar = Progress(len(tasks), "bench robustness", enabled=progress)
    results: dict[str, list[dict[str, Any]]] = {c.name: [] for c in selected}
    if workers > 1:
        with ProcessPoolExecutor(workers) as pool:
            for r in pool.map(run_scene, tasks):
                results[r["cell"]].append(r)
                bar.update()
    else:
        for t in tasks:
            r = run_scene(t)
            results[r["cell"]].append(r)
            bar.update()
    matrix = {name: _summary(rs) for name, rs in results.items()}
    report: dict[str, Any] = {
        "bench": "robustness",
        "scenes_per_cell": scenes,
        "frames_per_scene": frames,
        "auto_exposure": auto_exposure,
        "targets": TARGETS,
        "cells": matrix,
        # A cell of 18 poses cannot tell 95 % coverage from 100 % (18 of 18 comes up 40 % of the
        # time at 95 %); all cells together can, and their interval is narrow.
        "pooled": _summary([r for rs in results.values() for r in rs]),
        "short": [
            n for n, c in matrix.items() if not all(v is not False for v in c["pass"].values())
        ],
    }
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "robustness.json").write_text(
            json.dumps({**report, "scenes": results}, indent=1)
        )
        from ringlocd.bench.plots import robustness_heatmap

        report["plots"] = robustness_heatmap(matrix, out_dir)
    return report


def _fmt(v: float | None, f: str) -> str:
    return "-" if v is None else format(v, f)


def _interval(ci: tuple[float, float] | None) -> str:
    return "-" if ci is None else f"{ci[0]:.3f}-{ci[1]:.3f}"


def text(report: dict[str, Any]) -> str:
    """A readable matrix: a row per cell, a mark on every figure short of its target."""
    head = (
        f"{'cell':<24} {'rings':>5} {'near':>4} {'recall':>7} {'FP':>3} {'p95 mm':>7} "
        f"{'MDM<=450':>8} {'MDM>450':>8} {'cover':>6} {'95% CI':>12} {'along':>6} {'z':>5}  "
        "main rejection"
    )
    lines = [
        f"bench robustness: {report['scenes_per_cell']} scenes x {report['frames_per_scene']} "
        "frames per cell, 300-600 mm, 0-45 deg, 3 rings + 1 look-alike each, "
        + ("auto exposure" if report.get("auto_exposure", True) else "fixed exposure"),
        head,
    ]
    rows = [*report["cells"].items(), ("all cells, pooled", report["pooled"])]
    for name, c in rows:
        p = c["pass"]

        def mark(k: str, p: dict[str, bool | None] = p, c: dict[str, Any] = c) -> str:
            if p[k] is False:
                return "!"
            lo, hi = COVERAGE  # a coverage outside the band that its interval cannot rule out
            soft = k == "coverage" and c[k] is not None and not lo <= c[k] <= hi
            return "?" if soft else " "

        top = next(iter(c["rejections"].items()), None)
        lines.append(
            f"{name:<24} {c['truth']:>5} {c.get('beyond_reach', 0):>4} "
            f"{_fmt(c['recall'], '.3f'):>6}{mark('recall')} "
            f"{c['false_positives']:>2}{mark('false_positives')} "
            f"{_fmt(c['err_p95_mm'], '.3f'):>6}{mark('err_p95_mm')} "
            f"{_fmt(c['mdm_near_mm'], '.3f'):>7}{mark('mdm_near_mm')} "
            f"{_fmt(c['mdm_far_mm'], '.3f'):>7}{mark('mdm_far_mm')} "
            f"{_fmt(c['coverage'], '.3f'):>5}{mark('coverage')} {_interval(c['coverage_ci']):>12} "
            f"{_fmt(c.get('along_bias_mm'), '+.3f'):>6} {_fmt(c.get('along_z_rms'), '.2f'):>5}  "
            f"{'' if top is None else f'{top[0]} ({top[1]})'}"
        )
    t = report["targets"]
    lines.append(
        f"targets: recall >= {t['recall']}, FP 0, p95 <= {t['err_p95_mm']} mm, MDM <= "
        f"{t['mdm_near_mm']} / {t['mdm_far_mm']} mm, coverage {t['coverage'][0]}-"
        f"{t['coverage'][1]} (short where its 95 % interval misses that band); ! = short, "
        "? = coverage outside the band but within its interval. along = the error's mean along "
        "the line of sight (mm, - toward the camera), z = its rms z-score against the stated "
        "sigma there (1 is honest). near = rings nearer than the mode's stereo search reaches "
        "(347 mm in 800P), which give no depth on the device: left out of rings and recall. "
        f"{len(report['short'])} of {len(report['cells'])} cells short."
    )
    for f in report.get("plots", []):
        lines.append(f"wrote {f}")
    return "\n".join(lines)
