"""The learned ring detector (issue 4): training, the shipped ONNX model, errors, hard cases."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from ringlocd.cli import main as cli_main
from ringlocd.drivers import camera_for_url
from ringlocd.errors import BadFrame, BadRecording, ConfigError, ModelError
from ringlocd.frames import Intrinsics
from ringlocd.pipeline import PipelineConfig, locate_frame, locate_pair
from ringlocd.pipeline.detect import DETECT_SCALE, ClassicalDetector, make_detector, proposals
from ringlocd.pipeline.learned import (
    INPUT_SIZE,
    STRIDE,
    THRESHOLD_KEY,
    OnnxDetector,
    decode,
    shipped_model,
)
from ringlocd.recording import Take
from ringlocd.service.config import load_config
from ringlocd.training import scenes

from .conftest import SIM_URL

ROOT = Path(__file__).resolve().parent.parent
# The demo's scene: three rings, a sticker and an electrode, some tilt.
FIXED_SCENE = "sim://?seed=21&rings=3&distractors=2&tilt_deg=15&clock=virtual"


def _truth_boxes(truth: object, intr: object) -> np.ndarray:
    """True ring boxes in full-resolution pixel edges."""
    outlines, _, _, _ = scenes.label(truth, intr, np.zeros(3), (800 // 2, 1280 // 2))  # type: ignore[arg-type]
    return scenes.outline_boxes(outlines) * DETECT_SCALE


def _found_every_ring(mode: str) -> tuple[int, int, int, int, int]:
    """(rings, rings found, detections on no ring, poses on a ring, poses on no ring) of the
    shipped model and the refined pipeline on FIXED_SCENE."""
    det = OnnxDetector()
    config = PipelineConfig(detector=det)
    rings = hits = stray = true_poses = false_poses = 0
    with camera_for_url(FIXED_SCENE) as cam:
        for _ in range(2):
            gray, depth = cam.acquire(mode)
            assert gray.truth is not None
            truth = _truth_boxes(gray.truth, cam.intrinsics)
            found = proposals(det, gray.image)
            rings += len(truth)
            used = set()
            for t in truth:
                c = ((t[0] + t[2]) / 2, (t[1] + t[3]) / 2)
                near = [
                    k
                    for k, d in enumerate(found)
                    if np.hypot(d.centre[0] - c[0], d.centre[1] - c[1]) < 0.25 * (t[2] - t[0])
                ]
                hits += bool(near)
                used.update(near)
            stray += len(found) - len(used)
            result = locate_pair(gray, depth, cam.intrinsics, config)
            entries = [np.array(m.entry_point_mm) for m in gray.truth.markers]
            off = [
                min(np.linalg.norm(np.subtract(p.entry_point_mm, e)) for e in entries)
                for p in result.markers
            ]
            true_poses += sum(d <= 0.5 for d in off)
            false_poses += sum(d > 5.0 for d in off)
    return rings, hits, stray, true_poses, false_poses


@pytest.mark.parametrize("mode", ["static_balance", "oneshot"])
def test_shipped_model_finds_every_ring_and_no_stray_proposal_becomes_a_pose(mode: str) -> None:
    rings, hits, stray, true_poses, false_poses = _found_every_ring(mode)
    assert rings == 6
    assert hits == rings
    assert true_poses == rings  # each ring located, within 0.5 mm
    # A model that floods the ROIs with skin fails here. Trained over the variation layer and
    # close layouts, the model trades precision for recall (its card: 0.25 on varied held-out
    # images): in oneshot it proposes the sticker and the electrode in every frame and some of
    # the dots' texture (15 in the two frames at stop 35, 5 with the model before it; the
    # README's detector section weighs the trade); what matters is that the gates refuse every
    # one, and that they stay a few per ring.
    assert stray <= 3 * rings
    assert false_poses == 0, f"{false_poses} of {stray} stray proposals became poses"


def test_shipped_model_is_in_the_package_with_its_card() -> None:
    path = shipped_model()
    assert path.is_file()
    card = json.loads(path.with_suffix(".card.json").read_text())
    assert card["opset"] >= 17 and card["model"] == path.name
    assert "heldout" in card and card["heldout"]["onnx"]["images"] > 0
    assert OnnxDetector().threshold == card["score_threshold"] == card["calibration"]["threshold"]
    assert path.with_suffix(".card.md").read_text().startswith("# Model card")


_DIGEST = """
import hashlib, numpy as np
from ringlocd.drivers import camera_for_url
from ringlocd.pipeline.learned import OnnxDetector
with camera_for_url({url!r}) as cam:
    gray, _ = cam.acquire("static_balance")
maps = OnnxDetector().maps(np.ascontiguousarray(gray.image[::2, ::2]))
print(hashlib.sha256(maps.tobytes()).hexdigest())
"""


def test_detector_output_is_deterministic() -> None:
    det = OnnxDetector()
    with camera_for_url(SIM_URL) as cam:
        gray, _ = cam.acquire("static_balance")
    a = det.maps(np.ascontiguousarray(gray.image[::2, ::2]))
    b = det.maps(np.ascontiguousarray(gray.image[::2, ::2]))
    assert a.tobytes() == b.tobytes()
    w, h = INPUT_SIZE
    assert a.shape == (5, h // STRIDE, w // STRIDE)
    # Two fresh processes (new onnxruntime sessions, new thread pools) give the same bits too.
    digests = {
        subprocess.run(
            [sys.executable, "-c", _DIGEST.format(url=SIM_URL)],
            capture_output=True,
            text=True,
            check=True,
            timeout=120,
        ).stdout.strip()
        for _ in range(2)
    }
    assert digests == {hashlib.sha256(a.tobytes()).hexdigest()}


def test_decode_reads_a_peak_into_a_box() -> None:
    w, h = INPUT_SIZE
    maps = np.zeros((5, h // STRIDE, w // STRIDE), np.float32)
    maps[0, 10, 20] = 0.9
    maps[0, 10, 21] = 0.5  # a shoulder of the same peak, not a second ring
    maps[1:3, 10, 20] = 0.25, 0.75
    maps[3:5, 10, 20] = np.log(6.0), np.log(5.0)
    [(box, score)] = decode(maps, 0.35)
    assert score == pytest.approx(0.9)
    np.testing.assert_allclose(box, [81 - 12, 43 - 10, 81 + 12, 43 + 10])


def test_missing_model_is_named(tmp_path: Path) -> None:
    missing = tmp_path / "nope.onnx"
    with pytest.raises(ModelError, match=str(missing)):
        make_detector("onnx", missing)


def test_corrupt_model_is_named(tmp_path: Path) -> None:
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x08\x07not a model at all" * 20)
    with pytest.raises(ModelError, match=f"{bad}.*not a loadable ONNX model"):
        OnnxDetector(bad)


def test_a_model_without_its_threshold_is_refused(tmp_path: Path) -> None:
    onnx = pytest.importorskip("onnx")
    proto = onnx.load(str(shipped_model()))
    kept = [p for p in proto.metadata_props if p.key != THRESHOLD_KEY]
    del proto.metadata_props[:]
    proto.metadata_props.extend(kept)
    bare = tmp_path / "bare.onnx"
    onnx.save(proto, str(bare))
    with pytest.raises(ModelError, match=f"{bare}.*{THRESHOLD_KEY}"):
        OnnxDetector(bare)
    assert OnnxDetector(bare, threshold=0.3).threshold == 0.3  # calibration decodes so


def test_locate_with_a_corrupt_model_exits_2_naming_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.onnx"
    bad.write_text("garbage")
    rc = cli_main(["locate", "--source", SIM_URL, "--frames", "1", "--model", str(bad)])
    assert rc == 2
    assert str(bad) in capsys.readouterr().err


def test_daemon_with_a_missing_model_exits_2_naming_it(tmp_path: Path) -> None:
    missing = tmp_path / "gone.onnx"
    proc = subprocess.run(
        [sys.executable, "-m", "ringlocd", "run", "--source", SIM_URL, "--model", str(missing)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert str(missing) in proc.stderr and "Traceback" not in proc.stderr


def test_config_names_a_bad_detector(tmp_path: Path) -> None:
    cfg = tmp_path / "ringlocd.toml"
    cfg.write_text('[pipeline]\ndetector = "yolo"\n')
    with pytest.raises(ConfigError, match=r"\[pipeline\] detector: 'yolo'"):
        load_config(cfg)
    cfg.write_text('[pipeline]\ndetector = "classical"\nmodel = "x.onnx"\n')
    with pytest.raises(ConfigError, match=r"\[pipeline\] model"):
        load_config(cfg)


def test_runtime_import_path_has_no_torch() -> None:
    """`locate` end to end and the daemon's modules, in a fresh interpreter: no torch, no onnx."""
    code = (
        "import sys\n"
        "from ringlocd.cli import main\n"
        "import ringlocd.service.daemon\n"
        f"assert main(['locate', '--source', '{SIM_URL}', '--frames', '1']) == 0\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'onnx'))\n"
        "print('IMPORTED', bad)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    ).stdout
    assert "IMPORTED []" in out


def test_tiny_training_run_exports_a_loadable_reproducible_model(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    outs = []
    for name in ("a", "b"):
        out = tmp_path / name / "tiny.onnx"
        rc = cli_main(
            [
                *("train-detector", "--out", str(out), "--images", "2", "--epochs", "1"),
                *("--eval-images", "0", "--calibration-images", "2", "--seed", "3", "--json"),
            ]
        )
        assert rc == 0
        outs.append(out)
    det = OnnxDetector(outs[0])
    w, h = INPUT_SIZE
    assert det.maps(np.zeros((h, w), np.uint8)).shape == (5, h // STRIDE, w // STRIDE)
    card = json.loads(outs[0].with_suffix(".card.json").read_text())
    assert card["train_config"]["seed"] == 3 and card["data"]["images"] == 2
    assert card["calibration"]["images"] == 2 and det.threshold == card["score_threshold"]
    assert outs[0].read_bytes() == outs[1].read_bytes()  # same arguments, same model


def test_train_detector_refuses_a_take_without_truth(tmp_path: Path, sim_take: Path) -> None:
    take = tmp_path / "real"
    take.mkdir()
    for f in sim_take.iterdir():
        if f.name != "truth.jsonl":
            (take / f.name).write_bytes(f.read_bytes())
    with pytest.raises(BadRecording, match=r"truth\.jsonl.*no ground truth"):
        list(scenes.from_take(take))


def test_keep_hard_keeps_only_hard_frames_and_they_train(tmp_path: Path) -> None:
    # A sticker and an electrode: the classical detector proposes both and the learned one not
    # both, so these frames are disagreements (the 3D gates reject the proposals).
    hard = tmp_path / "hard"
    assert (
        cli_main(
            [
                *("record", "--source", "sim://?seed=4&rings=1&distractors=2&clock=virtual"),
                *("--frames", "2", "--out", str(hard), "--keep-hard", "--json"),
            ]
        )
        == 0
    )
    assert len(Take(hard)) == 2
    samples = list(scenes.from_take(hard))
    assert [len(s.outlines) for s in samples] == [1, 1]
    assert samples[0].image.shape == (400, 640)
    # The same ring, labelled from the take's truth, sits where the learned detector finds it
    # (it may propose a look-alike too: the gates refuse those).
    box = samples[0].boxes[0]
    centres = [(f[0][:2] + f[0][2:]) / 2 for f in OnnxDetector().boxes(samples[0].image)]
    assert min(np.hypot(*(c - (box[:2] + box[2:]) / 2)) for c in centres) < 1.5
    # And a training run takes them in: a tiny run with the kept take counts its frames.
    pytest.importorskip("torch")
    out = tmp_path / "tiny.onnx"
    rc = cli_main(
        [
            *("train-detector", "--out", str(out), "--images", "2", "--epochs", "1"),
            *("--eval-images", "0", "--calibration-images", "2", "--seed", "3"),
            *("--extra-take", str(hard), "--json"),
        ]
    )
    assert rc == 0
    card = json.loads(out.with_suffix(".card.json").read_text())
    assert card["data"]["images"] == 2 + 2  # two rendered, two kept
    assert card["train_config"]["extra_takes"] == [str(hard)]


def test_keep_hard_needs_the_learned_detector(capsys: pytest.CaptureFixture[str]) -> None:
    rc = cli_main(
        [
            *("record", "--source", SIM_URL, "--frames", "1", "--out", "/nonexistent/x"),
            *("--keep-hard", "--detector", "classical"),
        ]
    )
    assert rc == 2 and "--keep-hard" in capsys.readouterr().err


def test_the_learned_detector_names_a_frame_size_it_cannot_take() -> None:
    gray = np.zeros((480, 640), np.uint8)
    depth = np.zeros((480, 640), np.uint16)
    intr = Intrinsics(640, 480, 500.0, 500.0, 319.5, 239.5)
    with pytest.raises(BadFrame, match=r"1280x800.*--detector classical"):
        locate_frame(gray, depth, intr)


def test_keep_hard_skips_easy_frames(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    easy = tmp_path / "easy"
    rc = cli_main(
        [
            *("record", "--source", "sim://?seed=4&rings=1&clock=virtual", "--frames", "2"),
            *("--out", str(easy), "--keep-hard", "--json"),
        ]
    )
    assert rc == 0
    assert json.loads(capsys.readouterr().out)["frames"] == 0


def test_heldout_stream_never_repeats_a_training_scene() -> None:
    train = {scenes.draw_spec("train", s, i).seed for s in range(3) for i in range(200)}
    held = {scenes.draw_spec("heldout", 0, i).seed for i in range(400)}
    assert not train & held


def test_detector_bench_scores_learned_and_classical(tmp_path: Path) -> None:
    from ringlocd.bench import detector

    res = detector.run(3, progress=False, workers=1, out_dir=tmp_path)
    for name in ("onnx", "classical"):
        r = res[name]
        assert r["images"] == 3 and r["rings"] == sum(
            b["rings"] for b in r["recall_by_tilt"].values()
        )
        assert 0 <= r["found"] <= r["rings"]
    # The shipped model's claim, on held-out images: it finds the rings (model card: all of them).
    assert res["onnx"]["found"] >= 0.95 * res["onnx"]["rings"] > 0
    assert (tmp_path / "detector.json").is_file()
    assert "recall, tilt 0-45" in detector.text(res)


def test_classical_stays_available() -> None:
    assert isinstance(make_detector("classical"), ClassicalDetector)
    with pytest.raises(ValueError, match="unknown detector 'yolo'"):
        make_detector("yolo")


def test_wheel_holds_every_module_and_the_model(tmp_path: Path) -> None:
    """What `pip install .` (systemd/install.sh) gets: every package and the shipped model."""
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(tmp_path), str(ROOT)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    [wheel] = tmp_path.glob("ringlocd-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for top, pkg in (
        ("ringlocd", "ringlocd"),
        ("drivers", "ringlocd/drivers"),
        ("service", "ringlocd/service"),
    ):
        for f in (ROOT / top).rglob("*.py"):
            assert f"{pkg}/{f.relative_to(ROOT / top).as_posix()}" in names
    for suffix in (".onnx", ".card.json", ".card.md"):
        assert f"ringlocd/models/ring_detector{suffix}" in names
    for f in (ROOT / "ringlocd" / "schemas").glob("*.schema.json"):
        assert f"ringlocd/schemas/{f.name}" in names  # `ringlocd schema` works when installed
