"""``ringlocd verify``: accuracy verification with a phantom of known geometry.

A phantom is a rigid plate holding 3-6 rings at known positions, written as a small JSON file::

    {"schema": "ringloc.phantom/1", "name": "plate-4", "tolerance_mm": 0.1,
     "rings": [{"id": "A", "centre_mm": [0, 0, 0]}, {"id": "B", "centre_mm": [80, 0, 0]}, ...]}

``centre_mm`` is each ring's centre on the plate (its entry point), in the plate's own frame, in
mm; ``tolerance_mm`` is how well those positions are known (how the plate was measured).

Over N frames, every located constellation is matched to the phantom (the assignment with the
smallest rigid-fit residual, so the order in the image does not matter) and measured:

- every pairwise distance against the phantom's: mean error, spread, worst frame;
- the RMS of the rigid fit of the measured constellation to the phantom, per frame;
- the repeatability of each ring (mean distance from its mean position, as the paper reports).

Each line passes or fails against a bound (default 0.3 mm). Distances and fit residuals do not
depend on where the camera is, so the plate can be anywhere in view. The exit status is 0 when
every line passed. The simulator renders a phantom (``sim://?phantom=FILE``), so CI runs the
check on a phantom that passes and on one deliberately built 0.5 mm off, which fails.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ringlocd.commands.common import positive
from ringlocd.errors import ConfigError
from ringlocd.modes import DEFAULT_MODE, MODES

SCHEMA = "ringloc.phantom/1"
DEFAULT_BOUND_MM = 0.3
MAX_RINGS = 6


@dataclass(frozen=True)
class Phantom:
    """Ring ids and centres (plate frame, mm), and how well they are known."""

    name: str
    ids: tuple[str, ...]
    centres: np.ndarray  # (n, 3)
    tolerance_mm: float


def load_phantom(path: str | Path) -> Phantom:
    """Read and check a phantom file; ConfigError names the file and what is wrong."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(f"phantom {p}: {exc}") from None
    if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
        raise ConfigError(f"phantom {p}: 'schema' must be {SCHEMA!r}")
    rings = doc.get("rings")
    if not isinstance(rings, list) or not 3 <= len(rings) <= MAX_RINGS:
        raise ConfigError(f"phantom {p}: 'rings' must list 3 to {MAX_RINGS} rings")
    ids, centres = [], []
    for k, ring in enumerate(rings):
        c = ring.get("centre_mm") if isinstance(ring, dict) else None
        if not (
            isinstance(c, list)
            and len(c) == 3
            and all(isinstance(v, int | float) and math.isfinite(v) for v in c)
        ):
            raise ConfigError(f"phantom {p}: rings[{k}].centre_mm must be 3 numbers (mm)")
        ids.append(str(ring.get("id", chr(ord("A") + k))))
        centres.append([float(v) for v in c])
    if len(set(ids)) != len(ids):
        raise ConfigError(f"phantom {p}: ring ids must be unique, got {ids}")
    arr = np.array(centres)
    closest = min(np.linalg.norm(a - b) for a, b in itertools.combinations(arr, 2))
    if closest < 30.0:
        raise ConfigError(f"phantom {p}: rings {closest:.1f} mm apart; 24 mm rings need 30")
    tol = doc.get("tolerance_mm", 0.1)
    if not isinstance(tol, int | float) or not 0 <= tol < 1:
        raise ConfigError(f"phantom {p}: 'tolerance_mm' must be a number in [0, 1)")
    return Phantom(str(doc.get("name", p.stem)), tuple(ids), arr, float(tol))


def rigid_fit(model: np.ndarray, measured: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Rotation R and translation t with R @ model + t closest to measured (Kabsch), and the
    RMS residual in mm."""
    cm, cs = model.mean(axis=0), measured.mean(axis=0)
    u, _, vt = np.linalg.svd((model - cm).T @ (measured - cs))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    t = cs - rot @ cm
    res = measured - (model @ rot.T + t)
    return rot, t, float(np.sqrt(np.mean(np.sum(res * res, axis=1))))


def assign(phantom: Phantom, points: np.ndarray) -> tuple[tuple[int, ...], float] | None:
    """Which located point is which phantom ring: the assignment with the smallest rigid-fit
    RMS; None when fewer points than rings were located."""
    n = len(phantom.ids)
    if len(points) < n:
        return None
    best: tuple[tuple[int, ...], float] | None = None
    for perm in itertools.permutations(range(len(points)), n):
        _, _, rms = rigid_fit(phantom.centres, points[list(perm)])
        if best is None or rms < best[1]:
            best = (perm, rms)
    return best


@dataclass(frozen=True)
class Line:
    """One line of the verification."""

    name: str
    status: str  # pass or fail
    value: Any
    reason: str


def _pair_lines(phantom: Phantom, frames: list[np.ndarray], bound: float) -> list[Line]:
    out = []
    for i, j in itertools.combinations(range(len(phantom.ids)), 2):
        nominal = float(np.linalg.norm(phantom.centres[i] - phantom.centres[j]))
        err = np.array([np.linalg.norm(f[i] - f[j]) - nominal for f in frames])
        worst = int(np.argmax(np.abs(err)))
        name = f"{phantom.ids[i]}-{phantom.ids[j]}"
        out.append(
            Line(
                f"distance {name}",
                "pass" if abs(err[worst]) <= bound else "fail",
                {
                    "nominal_mm": round(nominal, 3),
                    "mean_mm": round(float(err.mean()), 4),
                    "sd_mm": round(float(err.std()), 4),
                    "worst_mm": round(float(err[worst]), 4),
                    "worst_frame": worst,
                },
                f"{nominal:.2f} mm: error mean {err.mean():+.3f}, sd {err.std():.3f}, "
                f"worst {err[worst]:+.3f} (frame {worst}; bound {bound})",
            )
        )
    return out


def _fit_and_repeatability(phantom: Phantom, frames: list[np.ndarray], bound: float) -> list[Line]:
    rms = [rigid_fit(phantom.centres, f)[2] for f in frames]
    worst = int(np.argmax(rms))
    out = [
        Line(
            "rigid fit",
            "pass" if rms[worst] <= bound else "fail",
            {"mean_rms_mm": round(float(np.mean(rms)), 4), "worst_rms_mm": round(rms[worst], 4)},
            f"RMS mean {np.mean(rms):.3f} mm, worst {rms[worst]:.3f} "
            f"(frame {worst}; bound {bound})",
        )
    ]
    stack = np.stack(frames)  # (frames, rings, 3)
    for k, ring in enumerate(phantom.ids):
        pts = stack[:, k]
        mdm = float(np.mean(np.linalg.norm(pts - pts.mean(axis=0), axis=1)))
        out.append(
            Line(
                f"repeatability {ring}",
                "pass" if mdm <= bound else "fail",
                round(mdm, 4),
                f"mean deviation from the mean {mdm:.3f} mm over {len(frames)} frames",
            )
        )
    return out


def verify_constellations(
    phantom: Phantom, located: Sequence[np.ndarray], bound: float = DEFAULT_BOUND_MM
) -> list[Line]:
    """Lines for the located entry points of each frame ((k, 3) arrays, any order)."""
    frames, missing = [], 0
    for pts in located:
        match = assign(phantom, np.asarray(pts, dtype=float).reshape(-1, 3))
        if match is None:
            missing += 1
            continue
        frames.append(np.asarray(pts, dtype=float)[list(match[0])])
    lines = [
        Line(
            "every ring located",
            "pass" if missing == 0 and frames else "fail",
            {"frames": len(located), "incomplete": missing},
            f"{len(located) - missing} of {len(located)} frames located all "
            f"{len(phantom.ids)} rings",
        )
    ]
    if len(frames) >= 1:
        lines += _pair_lines(phantom, frames, bound)
        lines += _fit_and_repeatability(phantom, frames, bound)
    return lines


def measure(source: str, mode: str, frames: int) -> list[np.ndarray]:
    """Entry points located in ``frames`` acquisitions from ``source``."""
    from ringlocd.drivers import camera_for_url
    from ringlocd.pipeline import locate_pair
    from ringlocd.progress import Progress

    out = []
    with camera_for_url(source) as cam:
        for _ in Progress(frames, "verify").iterate(range(frames)):
            gray, depth = cam.acquire(mode)
            result = locate_pair(gray, depth, cam.intrinsics)
            out.append(np.array([m.entry_point_mm for m in result.markers]).reshape(-1, 3))
    return out


def render(phantom: Phantom, lines: list[Line]) -> str:
    """Readable lines with a summary."""
    rows = [f"ringlocd verify: phantom {phantom.name} ({len(phantom.ids)} rings)"]
    rows += [f"  {ln.status.upper():<5} {ln.name:<18} {ln.reason}" for ln in lines]
    bad = sum(ln.status != "pass" for ln in lines)
    rows.append("all passed" if not bad else f"{bad} line(s) failed")
    return "\n".join(rows)


def add_parser(sub: Any, source_type: Callable[[str], str]) -> None:
    """The ``verify`` subcommand."""
    p = sub.add_parser(
        "verify",
        help="accuracy verification with a phantom of known geometry (exit 1 unless all pass)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--source", type=source_type, required=True, help="camera URL or take")
    p.add_argument("--phantom", type=Path, required=True, metavar="FILE", help="phantom JSON")
    p.add_argument("--mode", choices=list(MODES), default=DEFAULT_MODE, help="quality mode")
    p.add_argument("--frames", type=positive, default=10, help="frames to measure (default: 10)")
    p.add_argument(
        "--bound",
        type=float,
        default=DEFAULT_BOUND_MM,
        help="pass bound in mm for every line (default: %(default)s)",
    )
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Measure, verify and print; 0 when every line passed."""
    phantom = load_phantom(args.phantom)
    lines = verify_constellations(phantom, measure(args.source, args.mode, args.frames), args.bound)
    ok = all(ln.status == "pass" for ln in lines)
    if args.json:
        doc = {"phantom": phantom.name, "passed": ok, "lines": [asdict(ln) for ln in lines]}
        print(json.dumps(doc, indent=2))
    else:
        print(render(phantom, lines))
    return 0 if ok else 1
