"""The localisation pipeline on small simulated takes: rings found, distractors gated, same bits."""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from ringlocd.bench.matching import match, normal_error_deg
from ringlocd.cli import main as cli_main
from ringlocd.clock import VirtualClock
from ringlocd.drivers import camera_for_url
from ringlocd.errors import BadFrame
from ringlocd.frames import DepthFrame, GrayFrame, Intrinsics
from ringlocd.pipeline import FrameResult, PipelineConfig, locate_frame, locate_pair
from ringlocd.pipeline.detect import ClassicalDetector
from ringlocd.pipeline.workers import ring_processes

SCENE = "sim://?seed=21&rings=3&distractors=2&tilt_deg=20&clock=virtual"
DISTRACTORS = "sim://?seed=22&rings=0&distractors=4&tilt_deg=10&clock=virtual"


def _capture(url: str, mode: str = "static_balance") -> tuple[GrayFrame, DepthFrame, Intrinsics]:
    with camera_for_url(url, clock=VirtualClock()) as cam:
        gray, depth = cam.acquire(mode)
        return gray, depth, cam.intrinsics


@pytest.fixture(scope="module")
def scene() -> tuple[GrayFrame, DepthFrame, Intrinsics]:
    return _capture(SCENE)


def _canon(result: FrameResult) -> str:
    d = result.as_dict()
    d.pop("latency_ms")
    return json.dumps(d, sort_keys=True)


def test_every_ring_is_found_close_to_the_truth(
    scene: tuple[GrayFrame, DepthFrame, Intrinsics],
) -> None:
    gray, depth, intr = scene
    result = locate_frame(gray.image, depth.depth, intr)
    assert depth.truth is not None
    m = match(result.markers, depth.truth.markers)
    assert None not in m.of_truth and m.false_positives == ()
    for j, i in enumerate(m.of_truth):
        assert i is not None
        pose, truth = result.markers[i], depth.truth.markers[j]
        err = np.linalg.norm(np.subtract(pose.entry_point_mm, truth.entry_point_mm))
        assert err < 0.5
        assert pose.normal is not None and normal_error_deg(pose.normal, truth.normal) < 2.0
        assert pose.quality["method"] == "refined" and pose.quality["points"] > 100
        assert pose.top_centre_mm is not None
    assert set(result.latency_ms) >= {
        "enhance",
        "detect",
        "mask",
        "cloud",
        "fit",
        "register",
        "gate",
        "total",
    }


def test_each_distractor_gets_a_geometric_rejection() -> None:
    gray, depth, intr = _capture(DISTRACTORS)
    assert locate_frame(gray.image, depth.depth, intr).markers == ()  # the learned detector
    # The classical detector proposes every look-alike: the 3D gates must refuse each one.
    result = locate_frame(
        gray.image, depth.depth, intr, PipelineConfig(detector=ClassicalDetector())
    )
    assert result.markers == ()
    assert depth.truth is not None and len(depth.truth.distractors) == 4
    for d in depth.truth.distractors:
        c = d.centre_mm
        u, v = intr.fx * c[0] / c[2] + intr.cx, intr.fy * c[1] / c[2] + intr.cy
        reasons = [
            r.reason
            for r in result.rejected
            if r.roi[0] <= u <= r.roi[0] + r.roi[2] and r.roi[1] <= v <= r.roi[1] + r.roi[3]
        ]
        assert reasons, f"no rejection for the {d.kind} at ({u:.0f}, {v:.0f})"
        assert any(word in reasons[0] for word in ("height", "not flat", "radius")), reasons


def test_same_input_gives_the_same_bits_serial_threaded_or_in_worker_processes(
    scene: tuple[GrayFrame, DepthFrame, Intrinsics],
) -> None:
    """The rings may run inline, on threads or on the daemon's worker processes (each sent only
    its ROI's task): the same bits every way, also with the speckled oneshot image and with a
    ring that moved between the gray images around the depth step (the after-image's window),
    and with the IR pair's windows of a matched depth."""
    gray, depth, intr = scene
    first = _canon(locate_frame(gray.image, depth.depth, intr))
    assert _canon(locate_frame(gray.image, depth.depth, intr)) == first
    oneshot = _capture(SCENE, "oneshot")
    moved = _capture("sim://?seed=5&rings=3&tilt_deg=30&motion_mm=0.4&clock=virtual")
    matched = _capture(
        "sim://?seed=7&rings=3&distance_mm=380&tilt_deg=30&clock=virtual&stereo=matched"
    )
    assert moved[1].after is not None and matched[1].pair is not None
    inline = [_canon(locate_pair(g, d, i)) for g, d, i in (oneshot, moved, matched)]
    assert all(json.loads(r)["markers"] for r in inline)
    with ThreadPoolExecutor(2) as pool, ring_processes(2) as rings:
        assert _canon(locate_frame(gray.image, depth.depth, intr, executor=pool)) == first
        got = locate_frame(gray.image, depth.depth, intr, executor=pool, ring_executor=rings)
        assert _canon(got) == first
        for (g, d, i), want in zip((oneshot, moved, matched), inline, strict=True):
            assert _canon(locate_pair(g, d, i, executor=pool, ring_executor=rings)) == want


def test_a_ring_reads_the_gray_images_only_inside_its_window(
    scene: tuple[GrayFrame, DepthFrame, Intrinsics],
) -> None:
    """A ring's task carries the gray and after-gray images inside its window only and pastes
    them into a blank frame; what lies outside the window must not matter, or the rings on
    worker processes would differ from the rings inline. Filling the outside white instead of
    black changes no bit."""
    from ringlocd.pipeline import locate

    gray, depth, intr = _capture("sim://?seed=5&rings=3&tilt_deg=30&motion_mm=0.4&clock=virtual")
    assert depth.after is not None
    first = _canon(locate_pair(gray, depth, intr))
    blank = locate._canvas

    def white(task: locate._RoiTask, image: np.ndarray) -> np.ndarray:
        out = blank(task, image)
        x, y, w, h = task.window
        keep = out[y : y + h, x : x + w].copy()
        out[:] = 255
        out[y : y + h, x : x + w] = keep
        return out

    try:
        locate._canvas = white  # type: ignore[assignment]
        assert _canon(locate_pair(gray, depth, intr)) == first
    finally:
        locate._canvas = blank  # type: ignore[assignment]


def test_all_zero_depth_rejects_every_ring_with_a_reason(
    scene: tuple[GrayFrame, DepthFrame, Intrinsics],
) -> None:
    gray, depth, intr = scene
    result = locate_frame(gray.image, np.zeros_like(depth.depth), intr)
    assert result.markers == ()
    assert len(result.rejected) >= 3 and all(r.reason for r in result.rejected)
    # Each ring's box is refused for its depth; a stray box (skin, a look-alike) may stop at the
    # blob analysis before its depth is read.
    assert depth.truth is not None
    for m in depth.truth.markers:
        u, v = intr.project(np.array([m.entry_point_mm]))[0]
        on_ring = [
            r
            for r in result.rejected
            if r.roi[0] <= u <= r.roi[0] + r.roi[2]
            and r.roi[1] <= v <= r.roi[1] + r.roi[3]
            and "depth points" in r.reason
        ]
        assert on_ring, (m, [(r.roi, r.reason) for r in result.rejected])


@pytest.mark.parametrize(
    "what", ["gray dtype", "depth dtype", "gray shape", "depth shape", "not an array"]
)
def test_wrong_shapes_and_dtypes_are_bad_frames(
    scene: tuple[GrayFrame, DepthFrame, Intrinsics], what: str
) -> None:
    gray, depth, intr = scene
    g: object = gray.image
    d: object = depth.depth
    if what == "gray dtype":
        g = gray.image.astype(np.float32)
    elif what == "depth dtype":
        d = depth.depth.astype(np.uint8)
    elif what == "gray shape":
        g = gray.image[:, :-1]
    elif what == "depth shape":
        d = depth.depth[:-2]
    else:
        d = depth.depth.tolist()
    with pytest.raises(BadFrame, match=r"^(gray|depth) is "):
        locate_frame(g, d, intr)  # type: ignore[arg-type]


def test_a_ring_cut_by_the_border_is_rejected_not_guessed(
    scene: tuple[GrayFrame, DepthFrame, Intrinsics],
) -> None:
    gray, depth, intr = scene
    # Shift the frame left so the right-hand ring (centre near u = 774, 26 px radius) ends up
    # with its rim a few pixels from the left border: seen whole, but without the skin around it.
    shift = 744
    g = np.zeros_like(gray.image)
    d = np.zeros_like(depth.depth)
    g[:, :-shift] = gray.image[:, shift:]
    d[:, :-shift] = depth.depth[:, shift:]
    result = locate_frame(g, d, intr)
    assert result.markers == ()  # the other ring is shifted out of the image; this one refused
    assert any("border" in r.reason for r in result.rejected)


def test_traditional_baseline_maps_the_circle_centre_through_depth(
    scene: tuple[GrayFrame, DepthFrame, Intrinsics],
) -> None:
    gray, depth, intr = scene
    result = locate_frame(gray.image, depth.depth, intr, PipelineConfig(method="traditional"))
    assert depth.truth is not None
    m = match(result.markers, depth.truth.markers)
    assert None not in m.of_truth
    for pose in result.markers:
        assert pose.normal is None and pose.quality["method"] == "traditional"
        units = pose.entry_point_mm[2] / intr.mm_per_unit()
        assert units == round(units)  # one depth pixel, in the depth's own units: no refinement
    # With no depth at the centre pixels, the baseline fails as in the paper's Table 1.
    holes = depth.depth.copy()
    for pose in result.markers:
        x, y, w, h = pose.roi
        holes[y + h // 4 : y + 3 * h // 4, x + w // 4 : x + 3 * w // 4] = 0
    failed = locate_frame(gray.image, holes, intr, PipelineConfig(method="traditional"))
    assert failed.markers == ()
    assert any("no depth at the circle centre" in r.reason for r in failed.rejected)


def test_locate_cli_prints_json_lines_and_survives_a_broken_frame(
    sim_take: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import shutil

    take = tmp_path / "take"
    shutil.copytree(sim_take, take)
    (take / "000001.gray.png").write_bytes(b"not a png")
    rc = cli_main(["locate", "--source", f"replay://{take}?pace=fast", "--format", "jsonl"])
    out, err = capsys.readouterr()
    lines = [json.loads(line) for line in out.splitlines()]
    assert rc == 1  # one frame failed, and the exit status says so
    assert [d["index"] for d in lines] == [0, 2]
    assert "000001.gray.png" in err
    for d in lines:
        assert set(d) == {"index", "markers", "rejected", "latency_ms"}
        assert len(d["markers"]) == 2
        for m in d["markers"]:
            assert set(m) >= {"entry_point_mm", "normal", "top_centre_mm", "quality"}


def test_locate_cli_table_is_readable(capsys: pytest.CaptureFixture[str]) -> None:
    rc = cli_main(
        [
            *("locate", "--source", "sim://?rings=1&distractors=1&clock=virtual", "--frames", "1"),
            *("--detector", "classical"),  # it proposes the sticker: the table shows a rejection
        ]
    )
    out = capsys.readouterr().out
    assert rc == 0
    assert "frame 0: 1 ring(s), 1 rejected" in out
    assert "refined" in out and "rejected at" in out
