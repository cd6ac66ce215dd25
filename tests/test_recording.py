"""Takes: record -> replay round trip, takes from other writers, malformed takes named."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from ringlocd.cli import main as cli_main
from ringlocd.clock import VirtualClock
from ringlocd.drivers import camera_for_url
from ringlocd.errors import BadRecording, EndOfStream
from ringlocd.pipeline import locate_pair
from ringlocd.recording import gray_name

from .conftest import SIM_URL
from .daemon_util import DaemonProcess
from .test_unattended import _health_until


def test_record_then_replay_is_bit_exact(sim_take: Path) -> None:
    live = camera_for_url(SIM_URL)
    replay = camera_for_url(f"replay://{sim_take}?pace=fast")
    with live, replay:
        assert replay.intrinsics == live.intrinsics
        for _ in range(3):
            g0, d0 = live.acquire("static_balance")
            g1, d1 = replay.acquire("static_balance")
            assert np.array_equal(g0.image, g1.image)
            assert np.array_equal(d0.depth, d1.depth)
            assert (g0.stamp_ns, d0.stamp_ns) == (g1.stamp_ns, d1.stamp_ns)
            assert (g0.device_ns, d0.device_ns) == (g1.device_ns, d1.device_ns)
            assert d1.mode == "static_balance"
            assert d1.truth is not None and d0.truth is not None
            assert d1.truth.markers == d0.truth.markers
        with pytest.raises(EndOfStream):
            replay.acquire("static_balance")


MATCHED_URL = "sim://?seed=7&rings=2&distractors=0&distance_mm=380&tilt_deg=20&stereo=matched"


def test_a_take_keeps_the_ir_pair_and_replays_its_poses_bit_exact(tmp_path: Path) -> None:
    # The simulator's matched depth carries the IR pair it was matched from: a take must keep it,
    # or a recorded case would replay through the matcher's depth instead, to other poses.
    out = tmp_path / "matched"
    rc = cli_main(["record", "--source", MATCHED_URL, "--frames", "1", "--out", str(out)])
    assert rc == 0
    assert {p.name for p in out.glob("000000.*.png")} >= {"000000.left.png", "000000.right.png"}
    live = camera_for_url(MATCHED_URL)
    replay = camera_for_url(f"replay://{out}?pace=fast")
    with live, replay:
        g0, d0 = live.acquire("static_balance")
        g1, d1 = replay.acquire("static_balance")
        intr = replay.intrinsics
    assert d0.pair is not None and d1.pair is not None
    for a, b in zip(d0.pair, d1.pair, strict=True):
        assert b.dtype == np.float32 and np.array_equal(a, b)  # the mean of 6 frames, exactly
    p0, p1 = locate_pair(g0, d0, intr), locate_pair(g1, d1, intr)
    assert p0.markers and [(m.entry_point_mm, m.r95_mm) for m in p0.markers] == [
        (m.entry_point_mm, m.r95_mm) for m in p1.markers
    ]
    # ... and they are the pair's poses, not the matcher's depth's.
    without = locate_pair(g1, replace(d1, pair=None), intr)
    assert [m.entry_point_mm for m in without.markers] != [m.entry_point_mm for m in p1.markers]


def _independent_take(root: Path, n: int = 2, width: int = 64, height: int = 48) -> Path:
    """Write a take the way another tool would: plain json and OpenCV, no ringlocd code."""
    root.mkdir()
    cam = {
        "width": width,
        "height": height,
        "intrinsic_matrix": [50.0, 0, 0, 0, 51.0, 0, 31.5, 23.5, 1],
        "schema": "ringloc.recording/1",
        "camera_id": "other",
        "depth_scale": 1000.0,
        "made_by": "test",
    }
    (root / "camera.json").write_text(json.dumps(cam))
    rng = np.random.default_rng(0)
    with (root / "frames.jsonl").open("w") as f:
        for i in range(n):
            gray = rng.integers(0, 256, (height, width), dtype=np.uint8)
            depth = rng.integers(0, 2000, (height, width), dtype=np.uint16)
            cv2.imwrite(str(root / f"{i:06d}.gray.png"), gray)
            cv2.imwrite(str(root / f"{i:06d}.depth.png"), depth)
            line = {
                "index": i,
                "gray_stamp_ns": 1000 + 10 * i,
                "depth_stamp_ns": 1005 + 10 * i,
                "mode": "oneshot",
                "note": "extra keys are allowed",
            }
            if i == 1:  # the IR pair, 8-bit in quarters of the sensor's level
                for side in ("left", "right"):
                    ir = rng.integers(0, 256, (height, width), dtype=np.uint8)
                    cv2.imwrite(str(root / f"{i:06d}.{side}.png"), ir)
                line["pair_units_per_dn"] = 4
            f.write(json.dumps(line) + "\n")
    return root


def test_replay_reads_a_take_from_another_writer(tmp_path: Path) -> None:
    root = _independent_take(tmp_path / "other")
    cam = camera_for_url(f"replay://{root}?pace=fast")
    with cam:
        intr = cam.intrinsics
        assert (intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy) == (
            64,
            48,
            50.0,
            51.0,
            31.5,
            23.5,
        )
        assert intr.baseline_mm == 0.0  # not in its camera.json: one frame's steps not known
        g, d = cam.acquire("oneshot")
        assert np.array_equal(g.image, cv2.imread(str(root / "000000.gray.png"), -1))
        assert np.array_equal(d.depth, cv2.imread(str(root / "000000.depth.png"), -1))
        assert (g.seq, g.stamp_ns, d.stamp_ns, g.truth) == (0, 1000, 1005, None)
        assert d.pair is None  # no "pair_units_per_dn": no pair
        _, d = cam.acquire("oneshot")
        assert d.pair is not None  # an 8-bit pair at its own unit
        assert np.array_equal(d.pair[1] * 4, cv2.imread(str(root / "000001.right.png"), -1))


def test_replay_keeps_the_recorded_pace_on_the_clock(tmp_path: Path) -> None:
    root = _independent_take(tmp_path / "paced", n=3)
    clock = VirtualClock()
    t0 = clock.monotonic()
    with camera_for_url(f"replay://{root}", clock=clock) as cam:
        for _ in range(3):
            cam.acquire("oneshot")
    # First gray at 1000 ns, last depth at 1025 ns: 25 ns of recorded time was waited out.
    assert clock.monotonic() - t0 == pytest.approx(25e-9, abs=2e-9)


def _break(root: Path, how: str) -> str:
    """Damage a copy of a good take; return the file the error must name."""
    if how == "no camera.json":
        (root / "camera.json").unlink()
        return "camera.json"
    if how == "bad json":
        (root / "frames.jsonl").write_text('{"index": 0, "gray_stamp_ns": 1,\n')
        return "frames.jsonl:1"
    if how == "bad schema":
        doc = json.loads((root / "camera.json").read_text())
        doc["schema"] = "something/2"
        (root / "camera.json").write_text(json.dumps(doc))
        return "camera.json"
    if how == "negative baseline":
        doc = json.loads((root / "camera.json").read_text())
        doc["baseline_mm"] = -75.0
        (root / "camera.json").write_text(json.dumps(doc))
        return "camera.json"
    if how in ("negative matching bias", "text matching bias"):
        doc = json.loads((root / "camera.json").read_text())
        doc["matching_bias_px"] = -0.1 if how.startswith("negative") else "0.1"
        (root / "camera.json").write_text(json.dumps(doc))
        return "'matching_bias_px' must be"  # the key, in camera.json's error
    if how == "missing png":
        (root / "000001.depth.png").unlink()
        return "000001.depth.png"
    if how == "8-bit depth":
        cv2.imwrite(str(root / "000001.depth.png"), np.zeros((48, 64), np.uint8))
        return "000001.depth.png"
    if how == "wrong size":
        cv2.imwrite(str(root / "000001.gray.png"), np.zeros((40, 64), np.uint8))
        return "000001.gray.png"
    if how == "colour gray":
        cv2.imwrite(str(root / "000000.gray.png"), np.zeros((48, 64, 3), np.uint8))
        return "000000.gray.png"
    if how == "missing pair image":
        (root / "000001.right.png").unlink()
        return "000001.right.png"
    if how == "colour pair image":
        cv2.imwrite(str(root / "000001.left.png"), np.zeros((48, 64, 3), np.uint8))
        return "000001.left.png"
    if how == "zero pair unit":
        lines = (root / "frames.jsonl").read_text().splitlines()
        lines[1] = lines[1].replace('"pair_units_per_dn": 4', '"pair_units_per_dn": 0')
        (root / "frames.jsonl").write_text("\n".join(lines) + "\n")
        return "frames.jsonl:2"
    if how == "unknown mode":
        lines = (root / "frames.jsonl").read_text().splitlines()
        lines[1] = lines[1].replace("oneshot", "warp")
        (root / "frames.jsonl").write_text("\n".join(lines) + "\n")
        return "frames.jsonl:2"
    raise AssertionError(how)


@pytest.mark.parametrize(
    "how",
    [
        "no camera.json",
        "bad json",
        "bad schema",
        "negative baseline",
        "negative matching bias",
        "text matching bias",
        "missing png",
        "8-bit depth",
        "wrong size",
        "colour gray",
        "missing pair image",
        "colour pair image",
        "zero pair unit",
        "unknown mode",
    ],
)
def test_malformed_takes_name_the_file(tmp_path: Path, how: str) -> None:
    root = _independent_take(tmp_path / "good")
    bad = tmp_path / "bad"
    shutil.copytree(root, bad)
    named = _break(bad, how)
    cam = camera_for_url(f"replay://{bad}?pace=fast")
    with pytest.raises(BadRecording) as err:
        cam.open()
        for _ in range(2):
            cam.acquire("oneshot")
    assert named in str(err.value)
    assert err.value.problem


def test_record_refuses_to_overwrite_a_take(
    sim_take: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = cli_main(["record", "--source", SIM_URL, "--frames", "1", "--out", str(sim_take)])
    assert rc == 2
    assert "already holds a take" in capsys.readouterr().err


def test_record_reports_a_bad_source_and_exits_nonzero(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = cli_main(
        ["record", "--source", "sim://?rings=9", "--frames", "1", "--out", str(tmp_path / "t")]
    )
    assert rc == 2
    assert "rings=9 is outside 0..6" in capsys.readouterr().err
    assert not (tmp_path / "t").exists()


@pytest.mark.slow
def test_a_daemon_on_a_take_skips_a_broken_frame_and_ends_offline_but_up(tmp_path: Path) -> None:
    take = tmp_path / "take"
    rc = cli_main(["record", "--source", SIM_URL, "--frames", "4", "--out", str(take), "--json"])
    assert rc == 0
    (take / gray_name(2)).write_bytes(b"\x89PNG\r\n\x1a\n not a png")  # frame 2 is broken
    d = DaemonProcess(f"replay://{take}?pace=fast")
    try:
        # Frames 0, 1 and 3 are processed, frame 2 is a fault that names its file, and the end
        # of the take leaves the daemon up, offline, saying why (documented: no replay again).
        d.wait_ready(processed=False)
        seen = _health_until(
            d, lambda h: h["state"] == "camera_offline" and h["frames"]["processed"] >= 3
        )
        last = seen[-1]
        assert "end of take" in last["reason"]
        assert last["frames"]["processed"] == 3
        assert last["faults"]["bad frame"] == 1
        assert gray_name(2) in last["last_error"]["message"]
        assert d.proc.poll() is None
        code, _, err = d.terminate()
        assert code == 0, err[-2000:]
    finally:
        if d.proc.poll() is None:
            d.proc.kill()


def test_locate_reads_a_take_as_fast_as_it_can(tmp_path: Path, sim_take: Path) -> None:
    take = tmp_path / "slow"
    shutil.copytree(sim_take, take)
    lines = (take / "frames.jsonl").read_text().splitlines()
    spread = []
    for k, line in enumerate(lines):  # recorded a minute apart: 2 min at the recorded pace
        doc = json.loads(line)
        for key in ("gray_stamp_ns", "depth_stamp_ns", "after_stamp_ns"):
            if key in doc:
                doc[key] += k * 60_000_000_000
        spread.append(json.dumps(doc))
    (take / "frames.jsonl").write_text("\n".join(spread) + "\n")
    out = subprocess.run(
        [sys.executable, "-m", "ringlocd", "locate", "--source", str(take), "--format", "jsonl"],
        capture_output=True,
        text=True,
        timeout=60,  # an analysis command does not wait out the recorded pace
    )
    assert out.returncode == 0, out.stderr
    assert len(out.stdout.splitlines()) == len(lines)
