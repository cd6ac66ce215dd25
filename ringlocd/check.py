"""``ringlocd check``: the first-day check of a camera, per quality mode, as pass/warn/fail lines.

An integrator runs it the day the camera arrives; ops run it after a service visit or a move. It
works on any source (``oak://``, ``sim://``, ``replay://``), through the camera contract only:
what a source cannot say (the simulator has no USB, a take no emitters) is ``n/a``, which does
not fail the check. The exit status is 0 when every line passed or is n/a, and 1 otherwise.

The bounds are operating guidance, each with its reason next to it:

- **depth fill** in the central quarter of the image (the middle half of each axis) with the
  projector on: skin and rings at 300-700 mm match almost everywhere there, so under 80% the
  projector, the exposure or the distance is off, and under 50% no ring can be located;
- **rate**: acquisitions per second, from the frames' own stamps, against the mode table's
  1 / cycle_s (the two steps and the gray image after them): under 80% the USB link or the host
  is too slow for the mode;
- **light switch**: the frames until the gray level settles must fit in the driver's settle
  wait (drivers/oak/settings.py, SETTLE_FRAMES), or gray images carry the projector's dots;
- **chip temperature**: the Myriad X is rated to 105 C at the junction: warn from 80, fail
  from 95;
- **clock**: the offset of the device clock to the host-synced time must not drift by more than
  1 ms per second over the run (beyond 2 ms of host scheduling jitter), or stamps stop meaning the
  time of exposure;
- **exposure control**: a gray image asked for at half the exposure must say so
  (``GrayFrame.exposure``) and be darker: its mean at most EXPOSURE_DARKER of the full one's (half
  the light collected, flood and room alike; the sensor's tone curve, gamma up to 1.4, gives
  0.5^(1/1.4) = 0.61, and its black level a little more), or the daemon's exposure control
  (ringlocd/exposure.py) steers nothing. A scene clipped at full exposure says less;
- **depth range**: the median valid depth in the central quarter, in mm through the intrinsics'
  depth unit: nearer than 150 mm no stereo pair of the OAK's 75 mm baseline measures, so the
  unit is wrong (a device that ignores the 1/8 mm asked of it puts a 400 mm scene at 50 mm);
  beyond 1500 mm the camera is not looking at the table;
- **intrinsics**: a horizontal field of view of 60-95 deg (OAK-D Pro mono: about 72-80) and a
  principal point within 10% of the image centre; anything else is not this camera's;
- **baseline**: the stereo baseline as calibrated, 72-78 mm (the OAK-D Pro is built at 75 mm);
  anything else is another pair or a unit slip (7.5 is centimetres). 0, not in the calibration,
  warns: one frame's depth is then taken as continuous, and its disparity steps are not stated
  in the poses' uncertainty (QualityMode.disparity_grid);
- **ir pair**, where the source delivers the rectified pair the depth was matched from
  (``DepthFrame.pair``; the pipeline then measures each ring's face on it): on tiles of
  PAIR_TILE_PX of the central quarter (those with depth almost throughout, spanning at most
  PAIR_SLOPE_PX of disparity), the right view is aligned to the left from the disparity the
  tile's depth states (_aligned). Where the views are the pair the depth came from, nearly
  every tile agrees within a pixel (under PAIR_AGREE, 80%: swapped or mirrored views, or views
  of another exposure: fail). The median row offset is the rectification's error, which the
  matcher and the pair's fit (which searches along rows only) both take as texture: up to
  0.25 px of the matching grid it passes, beyond 0.5 px it fails (recalibrate). The median
  disparity offset is what the depth's matcher leaves on the skin against the images: beyond
  0.5 px warns, beyond 1 px fails (the depth and the pair disagree by more than any sub-pixel
  matcher's bias). A scene steeper than about 30 deg at 400 mm has no such tile (n/a);
- **depth grid**, in the modes whose depth is one frame (dynamic_fast, oneshot): at least
  GRID_SHARE of the central quarter's depths lie on the grid that baseline and the mode's
  sub-pixel bits state (f B 2^bits / n for whole n, within half the unit). Less warns: the
  firmware divides by another baseline, or filters after matching, and the poses then bound the
  steps from the rms alone (pipeline/uncertainty.py). Its value also gives the share of odd n
  nearer than extended disparity's range starts: none would confirm the coarse steps the poses
  assume there, about half that the firmware's sub-pixel pass fills them in (modes.py).
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import cv2
import numpy as np

from ringlocd.commands.common import positive
from ringlocd.drivers import Camera, camera_for_url
from ringlocd.errors import BadFrame, CameraError
from ringlocd.frames import DepthFrame, GrayFrame, Intrinsics
from ringlocd.modes import MODES, QualityMode, get_mode
from ringlocd.pipeline.uncertainty import on_disparity_grid
from ringlocd.progress import Progress

FILL = (0.8, 0.5)  # pass from, warn from (share of valid depth in the central quarter)
RATE = (0.8, 0.5)  # pass from, warn from (share of the mode table's rate)
TEMPERATURE_C = (80.0, 95.0)  # warn from, fail from
DRIFT_MS_PER_S = 1.0
JITTER_MS = 2.0  # host scheduling moves a stamp by this much; only drift beyond it counts
DEPTH_RANGE_MM = (150.0, 1500.0)  # fail nearer (a wrong depth unit), warn farther
HFOV_DEG = (60.0, 95.0)
BASELINE_MM = (72.0, 78.0)
GRID_SHARE = 0.99  # one frame's depths on the stated disparity grid (the sim and the fake: 1.0)
CENTRE_SHARE = 0.10
PAIR_TILE_PX = 64  # one tile of the pair's check, on the matching grid
PAIR_AGREE = 0.8  # pass from (share of tiles whose views agree with the depth within a pixel)
# A tile whose disparity spans more (10th-90th percentile) is steeper than about 30 deg at
# 400 mm, or holds a ring's or a fold's walls: with its slopes fitted, 30% of such tiles at 45 deg
# still read over a pixel off the median depth's disparity, so it is left out.
PAIR_SLOPE_PX = 6.0
PAIR_ITERATIONS, PAIR_STEP_PX = 15, 1e-3  # the sub-pixel alignment's steps (_aligned)
PAIR_REACH_PX = 4  # how far it may move from the depth's disparity (beyond PAIR_SLOPE_PX / 2)
PAIR_KEEP_PX = PAIR_REACH_PX + 2  # the image kept around a tile: that reach, and the kernel's
PAIR_ROWS_PX = (0.25, 0.5)  # pass up to, warn up to (median row offset, matching grid px)
PAIR_DISPARITY_PX = (0.5, 1.0)  # pass up to, warn up to (median disparity offset, same px)
EXPOSURE_DARKER = 0.8  # the mean of a half-exposure gray image, as a share of the full one's
STATUSES = ("pass", "n/a", "warn", "fail")


@dataclass(frozen=True)
class Item:
    """One line of the check."""

    mode: str
    name: str
    status: str  # pass, n/a, warn or fail
    value: Any
    reason: str


def _graded(value: float, good: float, fair: float) -> str:
    return "pass" if value >= good else "warn" if value >= fair else "fail"


def _capture(camera: Camera, mode: QualityMode, frames: int) -> list[tuple[GrayFrame, DepthFrame]]:
    return [camera.acquire(mode) for _ in range(frames)]


def _central(depth: DepthFrame) -> np.ndarray:
    """The depth map's central quarter (the middle half of each axis), where the bounds look."""
    h, w = depth.depth.shape
    return depth.depth[h // 4 : 3 * h // 4, w // 4 : 3 * w // 4]


def _fill(depth: DepthFrame) -> float:
    return float((_central(depth) > 0).mean())


def _intrinsics_items(camera: Camera, mode: str) -> list[Item]:
    k = camera.intrinsics
    hfov = math.degrees(2 * math.atan(k.width / 2 / k.fx))
    off = max(abs(k.cx - (k.width - 1) / 2) / k.width, abs(k.cy - (k.height - 1) / 2) / k.height)
    value = {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "source": k.source or None}
    if not HFOV_DEG[0] <= hfov <= HFOV_DEG[1] or off > CENTRE_SHARE:
        status = "fail"
        reason = (
            f"horizontal FOV {hfov:.1f} deg, principal point {off:.0%} off centre: "
            "not an OAK-D Pro mono calibration"
        )
    elif not k.source:
        status, reason = "warn", f"HFOV {hfov:.1f} deg; their source is not recorded"
    else:
        status, reason = "pass", f"HFOV {hfov:.1f} deg, from {k.source}"
    return [Item(mode, "intrinsics", status, value, reason), _baseline_item(mode, k.baseline_mm)]


def _baseline_item(mode: str, baseline_mm: float) -> Item:
    if baseline_mm == 0:
        return Item(
            mode,
            "baseline",
            "warn",
            0.0,
            "not stated (a calibration without the stereo link, or a take without it): one "
            "frame's disparity steps are not stated in the poses",
        )
    if not BASELINE_MM[0] <= baseline_mm <= BASELINE_MM[1]:
        return Item(
            mode,
            "baseline",
            "fail",
            baseline_mm,
            f"{baseline_mm:g} mm: not an OAK-D Pro stereo pair (75 mm), or a unit slip",
        )
    return Item(mode, "baseline", "pass", baseline_mm, f"{baseline_mm:.2f} mm (built at 75)")


def _grid_item(mode: QualityMode, depth: DepthFrame, intr: Intrinsics) -> Item:
    grid = mode.disparity_grid(intr.fx, intr.baseline_mm)
    centre = _central(depth)
    z = centre[centre > 0] * intr.mm_per_unit()
    step = float(np.median(z)) ** 2 / grid.scale_mm if z.size and grid.scale_mm > 0 else 0.0
    why = (
        "averaged frames lie between the steps"
        if mode.depth_frames > 1
        else "no baseline stated"
        if grid.scale_mm <= 0
        else "no valid depth in the central quarter"
        if not z.size
        else "the steps are no coarser than the unit"
        if step <= intr.mm_per_unit()
        else ""
    )
    if why:
        return Item(mode.name, "depth grid", "n/a", None, why)
    share = float(np.mean(on_disparity_grid(z, grid.scale_mm, intr.mm_per_unit())))
    # Where extended disparity matched at half size, only even steps occur, or the sub-pixel
    # pass fills them in: the share of odd ones says which (modes.py; the poses assume even).
    near = z[z < grid.coarse_within_mm]
    odd = float(np.mean(np.rint(grid.scale_mm / near) % 2 == 1)) if near.size else None
    status = "pass" if share >= GRID_SHARE else "warn"
    reason = (
        f"{share:.1%} of one frame's depths on the stated disparity grid "
        f"({mode.subpixel_bits} bits, steps of {step:.2f} mm here; pass from {GRID_SHARE:.0%})"
    )
    if odd is not None:
        # Coarse steps leave no odd n (the 1/8 mm unit moves a depth by under a quarter step);
        # fine ones about half: 0.1 lies well between.
        holds = "every step" if odd > 0.1 else "every other step, as the poses assume"
        reason += f"; {odd:.0%} odd steps in extended disparity's range: it holds {holds}"
    if status == "warn":
        reason += ": another baseline or a filter after matching; the poses bound the steps by rms"
    return Item(mode.name, "depth grid", status, {"on_grid": round(share, 4), "odd": odd}, reason)


def pair_item(mode: QualityMode, depth: DepthFrame, intr: Intrinsics) -> Item:
    """The ir pair line of one depth frame (module docstring)."""
    if depth.pair is None:
        why = "the source delivers no IR pair: the poses carry the matcher's stated bias"
        return Item(mode.name, "ir pair", "n/a", None, why)
    if intr.baseline_mm <= 0:
        return Item(mode.name, "ir pair", "n/a", None, "no baseline stated")
    offsets = pair_offsets(depth, intr, mode.depth_scale_px)
    if len(offsets) == 0:
        why = "no tile of the central quarter has depth that is flat enough: face a flat target"
        return Item(mode.name, "ir pair", "n/a", None, why)
    agree = float(np.mean(np.all(np.abs(offsets) <= 1.0, axis=1)))  # NaN: not within
    matched = offsets[np.isfinite(offsets).all(axis=1)]
    d_px, rows_px = (float(v) for v in np.median(matched, axis=0)) if len(matched) else (0.0, 0.0)
    value = {"agree": round(agree, 3), "disparity_px": round(d_px, 3), "rows_px": round(rows_px, 3)}
    reason = (
        f"{agree:.0%} of {len(offsets)} tiles agree with the depth; rows {rows_px:+.2f} px, "
        f"disparity {d_px:+.2f} px against the depth's (matching grid)"
    )
    if agree < PAIR_AGREE:
        status = "fail"
        reason += ": the views are swapped, mirrored or not of the depth's exposure"
    else:
        status = max(
            _bounded(abs(rows_px), *PAIR_ROWS_PX),
            _bounded(abs(d_px), *PAIR_DISPARITY_PX),
            key=STATUSES.index,
        )
        if status != "pass":
            reason += "; rows: recalibrate; disparity: the matcher and the images disagree"
    return Item(mode.name, "ir pair", status, value, reason)


def pair_offsets(depth: DepthFrame, intr: Intrinsics, scale: int = 1) -> np.ndarray:
    """(disparity, row) offsets, in pixels of the matching grid (the output grid / ``scale``),
    of the right view against the left where each tile's median depth puts it: one row per
    tile of the central quarter that has depth almost throughout (NaN where the views do not
    match there). The pair's disparity is
    x_left - x_right, so a tile of the right view is read ``fx B / z`` to the left."""
    assert depth.pair is not None
    left, right, z = depth.pair[0], depth.pair[1], depth.depth.astype(np.float64)
    if scale > 1:
        # 400P modes match on half-size views, which the frame holds upsampled: they are
        # measured on the grid they were matched on, in its pixels.
        size = (left.shape[1] // scale, left.shape[0] // scale)
        left, right = (cv2.resize(v, size, interpolation=cv2.INTER_AREA) for v in (left, right))
        z = z[::scale, ::scale]
    f_b = intr.fx / scale * intr.baseline_mm / intr.mm_per_unit()  # disparity = f_b / z units
    t = PAIR_TILE_PX
    window = cv2.createHanningWindow((t, t), cv2.CV_64F)
    h, w = z.shape
    tiles = (
        _tile_offset(left, right, z[y : y + t, x : x + t], y, x, f_b, window)
        for y in range(h // 4, 3 * h // 4 - t + 1, t)
        for x in range(w // 4, 3 * w // 4 - t + 1, t)
    )
    return np.array([o for o in tiles if o is not None], dtype=np.float64).reshape(-1, 2)


def _tile_offset(
    left: np.ndarray,
    right: np.ndarray,
    z: np.ndarray,
    y: int,
    x: int,
    f_b: float,
    window: np.ndarray,
) -> tuple[float, float] | None:
    """One tile's (disparity, row) offset at (x, y), NaN where the views do not match there;
    None where its depth is sparse (a ring's walls, a shadow), too steep for one shift to hold,
    or its match lies off the image."""
    if np.mean(z > 0) < 0.8:
        return None
    spread = f_b / np.percentile(z[z > 0], [10, 90])
    if spread[0] - spread[1] > PAIR_SLOPE_PX:
        return None
    d = f_b / float(np.median(z[z > 0]))
    n, t, keep = round(d), z.shape[0], PAIR_KEEP_PX
    if x - n - keep < 0 or x - n + t + keep > right.shape[1] or y < keep:
        return None
    a = left[y : y + t, x : x + t].astype(np.float64)
    shift = _aligned(a, right, (x - n, y), window)
    # A tile the right view does not match near the depth's disparity disagrees: NaN.
    return (math.nan, math.nan) if shift is None else (n - shift[0] - d, shift[1])


def _aligned(
    a: np.ndarray, image: np.ndarray, at: tuple[int, int], window: np.ndarray
) -> tuple[float, float] | None:
    """The sub-pixel (dx, dy) at which ``image``'s tile from ``at`` matches ``a``: phase
    correlation for the whole pixels, then Gauss-Newton on the intensities (Lucas-Kanade) with
    a gain and an offset, and the shift's slopes across the tile, which a sloped surface has
    (its dots stretch between the views); the shift is the tile centre's. Phase correlation
    alone weights every frequency alike, so the sensor's noise and the dots' aliasing move its
    sub-pixel peak: half a pixel read 0.1-0.7 on shifted dots, where the intensity fit read it
    within 0.01. None where the fit moves beyond PAIR_REACH_PX or does not settle: the views
    do not match there."""
    t, x, y = a.shape[0], at[0], at[1]
    (sx, sy), _ = cv2.phaseCorrelate(a, image[y : y + t, x : x + t].astype(np.float64), window)
    keep = PAIR_KEEP_PX  # the caller left this much of the image around the tile
    crop = np.ascontiguousarray(image[y - keep : y + t + keep, x - keep : x + t + keep], np.float32)
    planes = (crop, np.gradient(crop, axis=1), np.gradient(crop, axis=0))
    vv, uu = np.mgrid[0:t, 0:t].astype(np.float32) - np.float32((t - 1) / 2)
    du, dv = uu.ravel().astype(np.float64), vv.ravel().astype(np.float64)
    centre = keep + (t - 1) / 2
    slope = np.zeros(2)  # the disparity's change per px across the tile (a sloped surface)
    target = a.ravel()
    for _ in range(PAIR_ITERATIONS):
        if max(abs(sx), abs(sy)) > PAIR_REACH_PX:
            return None
        mx = uu + (uu * slope[0] + vv * slope[1] + centre + sx).astype(np.float32)
        my = vv + np.float32(centre + sy)
        b, bx, by = (
            cv2.remap(p, mx, my, cv2.INTER_CUBIC).astype(np.float64).ravel() for p in planes
        )
        jac = np.column_stack([bx, by, bx * du, bx * dv, b, np.ones_like(b)])
        step = np.linalg.lstsq(jac, target - b, rcond=None)[0]
        sx, sy, slope = sx + float(step[0]), sy + float(step[1]), slope + step[2:4]
        if abs(step[0]) < PAIR_STEP_PX and abs(step[1]) < PAIR_STEP_PX:
            return sx, sy
    return None


def _bounded(value: float, good: float, fair: float) -> str:
    """Pass up to ``good``, warn up to ``fair``, fail beyond."""
    return "pass" if value <= good else "warn" if value <= fair else "fail"


def _range_item(mode: str, depth: DepthFrame, mm_per_unit: float) -> Item:
    centre = _central(depth)
    if not centre.any():
        return Item(mode, "depth range", "fail", None, "no valid depth in the central quarter")
    mm = float(np.median(centre[centre > 0])) * mm_per_unit
    near, far = DEPTH_RANGE_MM
    status = "fail" if mm < near else "warn" if mm > far else "pass"
    why = {
        "fail": f"nearer than {near:.0f} mm, which the stereo pair cannot measure: the depth unit "
        f"({mm_per_unit:g} mm) is not what the device sends",
        "warn": f"beyond {far:.0f} mm: not looking at the table",
        "pass": f"within {near:.0f}-{far:.0f} mm",
    }[status]
    return Item(mode, "depth range", status, round(mm, 1), f"median {mm:.0f} mm, {why}")


def _frame_items(
    mode: QualityMode, pairs: list[tuple[GrayFrame, DepthFrame]], intr: Intrinsics
) -> list[Item]:
    depth, mm_per_unit = pairs[-1][1], intr.mm_per_unit()
    out = [
        Item(
            mode.name,
            "depth size",
            "pass",
            f"{depth.depth.shape[1]}x{depth.depth.shape[0]}",
            f"{depth.depth.shape[1]}x{depth.depth.shape[0]}, on the gray grid",
        )
    ]
    fill = min(_fill(d) for _, d in pairs)
    out.append(
        Item(
            mode.name,
            "depth fill",
            _graded(fill, *FILL),
            round(fill, 3),
            f"{fill:.0%} valid in the central quarter, worst of {len(pairs)} frames "
            f"(pass from {FILL[0]:.0%})",
        )
    )
    out.append(_range_item(mode.name, depth, mm_per_unit))
    out.append(_grid_item(mode, depth, intr))
    out.append(pair_item(mode, depth, intr))
    stamps = [d.stamp_ns for _, d in pairs]
    if len(stamps) < 2 or stamps[-1] <= stamps[0]:
        out.append(Item(mode.name, "rate", "n/a", None, "needs 2 frames with rising stamps"))
    else:
        rate = (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1e9)
        share = rate * mode.cycle_s
        out.append(
            Item(
                mode.name,
                "rate",
                _graded(share, *RATE),
                round(rate, 3),
                f"{rate:.2f}/s, {share:.0%} of the mode's {1 / mode.cycle_s:.2f}/s",
            )
        )
    out.append(_clock_item(mode.name, pairs))
    return out


def _clock_item(mode: str, pairs: list[tuple[GrayFrame, DepthFrame]]) -> Item:
    rows = [(d.stamp_ns, d.device_ns) for _, d in pairs if d.device_ns is not None]
    if len(rows) < 2:
        return Item(mode, "clock drift", "n/a", None, "the source has no device clock")
    span_s = (rows[-1][0] - rows[0][0]) / 1e9
    offsets = [(host - dev) / 1e6 for host, dev in rows]
    drift = max(0.0, abs(offsets[-1] - offsets[0]) - JITTER_MS) / max(span_s, 1e-9)
    return Item(
        mode,
        "clock drift",
        "pass" if drift <= DRIFT_MS_PER_S else "warn",
        {"offset_ms": round(offsets[-1], 3), "drift_ms_per_s": round(drift, 4)},
        f"host minus device clock {offsets[-1]:.1f} ms, drifting {drift:.3f} ms/s over "
        f"{span_s:.1f} s (pass up to {DRIFT_MS_PER_S} ms/s)",
    )


def _device_items(camera: Camera, mode: QualityMode) -> list[Item]:
    f = camera.facts()
    out = []
    if f.usb_speed is None:
        out.append(Item(mode.name, "usb", "n/a", None, f"{camera.scheme}:// is not a USB device"))
    else:
        ok = f.usb_speed in ("super", "super_plus")
        out.append(
            Item(
                mode.name,
                "usb",
                "pass" if ok else "warn",
                f.usb_speed,
                "SuperSpeed" if ok else "below SuperSpeed: use a USB3 port and cable",
            )
        )
    if f.calibration is None:
        out.append(Item(mode.name, "calibration", "n/a", None, "no device calibration"))
    else:
        ok = f.calibration.startswith("present")
        out.append(
            Item(mode.name, "calibration", "pass" if ok else "fail", f.calibration, f.calibration)
        )
    if f.chip_temperature_c is None:
        out.append(Item(mode.name, "temperature", "n/a", None, "no chip sensor"))
    else:
        t = f.chip_temperature_c
        status = "fail" if t >= TEMPERATURE_C[1] else "warn" if t >= TEMPERATURE_C[0] else "pass"
        out.append(
            Item(mode.name, "temperature", status, round(t, 1), f"{t:.1f} C (Myriad X: 105 max)")
        )
    out.append(_switch_item(camera, mode, f.discarded_frames))
    return out


def _switch_item(camera: Camera, mode: QualityMode, discarded: int | None) -> Item:
    if mode.oneshot:
        return Item(mode.name, "light switch", "n/a", None, "oneshot does not switch the light")
    settle = camera.measure_switch(mode)
    if settle is None:
        return Item(mode.name, "light switch", "n/a", None, "the source has no emitters")
    from ringlocd.drivers.oak.settings import SETTLE_FRAMES

    return Item(
        mode.name,
        "light switch",
        "pass" if settle <= SETTLE_FRAMES else "fail",
        {"settle_frames": settle, "discarded_frames": discarded},
        f"gray level settled after {settle} frame(s); the driver waits {SETTLE_FRAMES}",
    )


def _exposure_item(camera: Camera, mode: QualityMode) -> Item:
    """Half the exposure, asked for: do the frames say so, and is the image darker?"""
    if camera.scheme == "replay":
        return Item(mode.name, "exposure", "n/a", None, "a take keeps its recorded exposure")
    full = camera.capture_gray(mode)
    camera.set_exposure(0.5)
    try:
        half = camera.capture_gray(mode)
    finally:
        camera.set_exposure(1.0)
    value = {"asked": 0.5, "had": round(half.exposure, 3)}
    ratio = float(np.mean(half.image)) / max(float(np.mean(full.image)), 1e-9)
    value["mean_ratio"] = round(ratio, 3)
    if abs(half.exposure - 0.5) > 0.05:
        return Item(
            mode.name, "exposure", "fail", value, f"asked x0.5, frames say x{half.exposure:.2f}"
        )
    ok = ratio <= EXPOSURE_DARKER
    return Item(
        mode.name,
        "exposure",
        "pass" if ok else "fail",
        value,
        f"at x0.5 the gray mean is {ratio:.0%} of x1's (pass up to {EXPOSURE_DARKER:.0%})",
    )


def check_mode(camera: Camera, mode: QualityMode, frames: int) -> list[Item]:
    """Every line for one mode (the camera is open)."""
    try:
        pairs = _capture(camera, mode, frames)
        exposure = _exposure_item(camera, mode)
    except (BadFrame, CameraError) as exc:
        return [Item(mode.name, "capture", "fail", None, str(exc)[:300])]
    items = _device_items(camera, mode) + _intrinsics_items(camera, mode.name)
    return [*items, *_frame_items(mode, pairs, camera.intrinsics), exposure]


def check_camera(
    camera: Camera, modes: Sequence[QualityMode], frames: int, progress: bool = True
) -> list[Item]:
    """Open the camera, check each mode, close it. A camera that cannot open is one fail line."""
    try:
        camera.open()
    except CameraError as exc:
        return [Item("-", "open", "fail", None, str(exc)[:300])]
    out: list[Item] = []
    bar = Progress(len(modes), "check", enabled=progress)
    try:
        for mode in bar.iterate(modes):
            out += check_mode(camera, mode, frames)
    finally:
        camera.close()
    return out


def render(source: str, items: list[Item]) -> str:
    """The check as readable lines, grouped by mode, with a summary."""
    lines = [f"ringlocd check: {source}"]
    mode = None
    for it in items:
        if it.mode != mode:
            mode = it.mode
            lines.append(f"{mode}")
        lines.append(f"  {it.status.upper():<5} {it.name:<13} {it.reason}")
    bad = [it for it in items if it.status in ("warn", "fail")]
    lines.append("all passed" if not bad else f"{len(bad)} line(s) did not pass")
    return "\n".join(lines)


def passed(items: list[Item]) -> bool:
    """True when no line is a warning or a failure."""
    return all(it.status in ("pass", "n/a") for it in items)


def add_parser(sub: Any, source_type: Callable[[str], str]) -> None:
    """The ``check`` subcommand."""
    p = sub.add_parser(
        "check",
        help="first-day check of a camera, per mode (pass/warn/fail; exit 1 unless all pass)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--source", type=source_type, required=True, help="camera URL or take")
    p.add_argument(
        "--mode",
        choices=[*MODES, "all"],
        default="all",
        help="one quality mode, or all of them (default: %(default)s)",
    )
    p.add_argument(
        "--frames", type=positive, default=4, help="acquisitions per mode (default: %(default)s)"
    )
    p.add_argument("--json", action="store_true", help="print the lines as JSON")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run the check for ``args`` and print it; 0 when every line passed."""
    modes = list(MODES.values()) if args.mode == "all" else [get_mode(args.mode)]
    items = check_camera(camera_for_url(args.source), modes, args.frames, not args.json)
    if args.json:
        doc = {"source": args.source, "passed": passed(items), "items": [asdict(i) for i in items]}
        print(json.dumps(doc, indent=2, default=_jsonable))
    else:
        print(render(args.source, items))
    return 0 if passed(items) else 1


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")
