"""The recording format ``ringloc.recording/1``: the one place that reads and writes takes.

A take is a directory::

    camera.json      Open3D PinholeCameraIntrinsic JSON (width, height, intrinsic_matrix as 9
                     numbers, column-major) plus "schema", "camera_id" and "depth_scale"
                     (depth units per metre; 1000 means mm). Extra keys are allowed.
    frames.jsonl     {"index": i, "gray_stamp_ns": int, "depth_stamp_ns": int, "mode": "..."}
                     one line per frame, indices strictly increasing. Extra keys are allowed;
                     ringlocd's own: the device clocks ("gray_device_ns", ...), the
                     after-image's stamps, "gray_exposure" (GrayFrame.exposure, when not 1) and
                     "pair_units_per_dn" (the IR pair's unit, when the take holds one).
    NNNNNN.gray.png  8-bit, one channel       (NNNNNN = zero-padded index)
    NNNNNN.depth.png 16-bit, one channel, 0 = invalid, registered to the gray image
    NNNNNN.after.png optional: 8-bit, the gray image after the depth step (DepthFrame.after),
                     when frames.jsonl's line has "after_stamp_ns"
    NNNNNN.left.png  optional: the rectified IR pair the depth was matched from (DepthFrame.pair,
    NNNNNN.right.png the mean of the mode's frames), 8- or 16-bit, one channel, in 1/u of the
                     sensor's 8-bit level, when frames.jsonl's line has "pair_units_per_dn": u
                     (ringlocd writes 16-bit at u = PAIR_UNITS_PER_DN)
    truth.jsonl      optional: {"index": i, "markers": [{"entry_point_mm": [x, y, z],
                     "normal": [nx, ny, nz]}], ...}

Every problem raises :class:`~ringlocd.errors.BadRecording` naming the file and what is wrong.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import cv2
import numpy as np

from ringlocd.errors import BadRecording
from ringlocd.frames import DepthFrame, DistractorTruth, GrayFrame, Intrinsics, MarkerTruth, Truth
from ringlocd.modes import MODES

SCHEMA = "ringloc.recording/1"
CAMERA_JSON = "camera.json"
FRAMES_JSONL = "frames.jsonl"
TRUTH_JSONL = "truth.jsonl"
# The IR pair's unit when ringlocd writes it: the mean of 1-6 or 8 frames of 8 bits lies on this
# grid exactly (the mode table's frame counts), and 255 of them still fit in 16 bits.
PAIR_UNITS_PER_DN = 240


def gray_name(index: int) -> str:
    """File name of frame ``index``'s gray image."""
    return f"{index:06d}.gray.png"


def depth_name(index: int) -> str:
    """File name of frame ``index``'s depth map."""
    return f"{index:06d}.depth.png"


def after_name(index: int) -> str:
    """File name of frame ``index``'s gray image after the depth step."""
    return f"{index:06d}.after.png"


def pair_names(index: int) -> tuple[str, str]:
    """File names of frame ``index``'s IR pair (left, right)."""
    return f"{index:06d}.left.png", f"{index:06d}.right.png"


@dataclass(frozen=True)
class FrameEntry:
    """One line of frames.jsonl."""

    index: int
    gray_stamp_ns: int
    depth_stamp_ns: int
    mode: str
    gray_device_ns: int | None = None  # extra keys ringlocd writes when the device has a clock
    depth_device_ns: int | None = None
    after_stamp_ns: int | None = None  # present when the take holds the after-image
    after_device_ns: int | None = None
    gray_exposure: float = 1.0  # the exposure the gray image had, as a multiple of its mode's
    pair_units_per_dn: float | None = None  # present when the take holds the IR pair


# --- camera.json ---------------------------------------------------------------------------------
def camera_json(intr: Intrinsics, camera_id: str) -> dict[str, Any]:
    """The camera.json document for ``intr``."""
    k = intr.matrix
    return {
        "schema": SCHEMA,
        "camera_id": camera_id,
        "width": intr.width,
        "height": intr.height,
        "intrinsic_matrix": [float(v) for v in k.T.ravel()],  # column-major, as Open3D writes it
        "depth_scale": intr.depth_scale,
        "registration_px": intr.registration_px,
        "intrinsics_source": intr.source,
        "baseline_mm": intr.baseline_mm,
        "matching_bias_px": intr.matching_bias_px,
    }


def _number(path: Path, doc: dict[str, Any], key: str, *, positive: bool = True) -> float:
    value = doc.get(key)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise BadRecording(path, f"{key!r} must be a number, got {value!r}")
    if positive and value <= 0:
        raise BadRecording(path, f"{key!r} must be positive, got {value!r}")
    return float(value)


def parse_camera_json(path: Path) -> tuple[Intrinsics, str]:
    """Read and check camera.json; return its intrinsics and camera id."""
    doc = _read_json(path)
    if doc.get("schema") != SCHEMA:
        raise BadRecording(path, f"'schema' must be {SCHEMA!r}, got {doc.get('schema')!r}")
    for key in ("width", "height"):
        if not isinstance(doc.get(key), int) or isinstance(doc.get(key), bool) or doc[key] <= 0:
            raise BadRecording(path, f"{key!r} must be a positive integer, got {doc.get(key)!r}")
    m = doc.get("intrinsic_matrix")
    if not isinstance(m, list) or len(m) != 9:
        raise BadRecording(path, "'intrinsic_matrix' must be a list of 9 numbers (column-major)")
    k = {f"intrinsic_matrix[{i}]": v for i, v in enumerate(m)}
    fx, fy = _number(path, k, "intrinsic_matrix[0]"), _number(path, k, "intrinsic_matrix[4]")
    cx = _number(path, k, "intrinsic_matrix[6]", positive=False)
    cy = _number(path, k, "intrinsic_matrix[7]", positive=False)
    depth_scale = _number(path, doc, "depth_scale")
    # Optional (older takes lack it): the depth-to-gray registration sigma, else the default.
    registration = (
        _number(path, doc, "registration_px", positive=False)
        if "registration_px" in doc
        else Intrinsics.registration_px
    )
    # Optional (older takes lack it): the stereo baseline, which says how one frame's depth is
    # stepped (QualityMode.disparity_grid); 0, not known, when absent.
    baseline = _number(path, doc, "baseline_mm", positive=False) if "baseline_mm" in doc else 0.0
    if baseline < 0:
        raise BadRecording(
            path, f"'baseline_mm' must be 0 (not known) or positive, got {baseline!r}"
        )
    # Optional (older takes lack it): the matcher's bias on the top face, else the default.
    bias = (
        _number(path, doc, "matching_bias_px", positive=False)
        if "matching_bias_px" in doc
        else Intrinsics.matching_bias_px
    )
    if bias < 0:
        raise BadRecording(path, f"'matching_bias_px' must be 0 or positive, got {bias!r}")
    source = doc.get("intrinsics_source", "")  # optional, as above
    if not isinstance(source, str):
        raise BadRecording(path, f"'intrinsics_source' must be a string, got {source!r}")
    camera_id = doc.get("camera_id", "replay")
    if not isinstance(camera_id, str) or not camera_id:
        raise BadRecording(path, f"'camera_id' must be a non-empty string, got {camera_id!r}")
    intr = Intrinsics(
        doc["width"],
        doc["height"],
        fx,
        fy,
        cx,
        cy,
        depth_scale,
        registration,
        source[:200],
        baseline,
        bias,
    )
    return intr, camera_id


def _read_json(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise BadRecording(path, "missing file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise BadRecording(path, f"cannot read: {exc}") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise BadRecording(
            path, f"bad JSON at line {exc.lineno} column {exc.colno}: {exc.msg}"
        ) from None
    if not isinstance(doc, dict):
        raise BadRecording(path, "expected a JSON object")
    return doc


def _read_jsonl(path: Path) -> list[tuple[str, dict[str, Any]]]:
    """Lines of a JSON-lines file as (where, object); blank lines are skipped."""
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise BadRecording(path, "missing file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise BadRecording(path, f"cannot read: {exc}") from None
    out = []
    for n, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        where = f"{path}:{n}"
        try:
            doc = json.loads(line)
        except json.JSONDecodeError as exc:
            raise BadRecording(where, f"bad JSON: {exc.msg}") from None
        if not isinstance(doc, dict):
            raise BadRecording(where, "expected a JSON object")
        out.append((where, doc))
    return out


def _int_field(where: str, doc: dict[str, Any], key: str) -> int:
    value = doc.get(key)
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise BadRecording(where, f"{key!r} must be a non-negative integer, got {value!r}")
    return value


def _positive_field(where: str, doc: dict[str, Any], key: str, default: float) -> float:
    value = doc.get(key, default)
    ok = isinstance(value, int | float) and not isinstance(value, bool)
    if not ok or not math.isfinite(value) or value <= 0:
        raise BadRecording(where, f"{key!r} must be a positive number, got {value!r}")
    return float(value)


def parse_frames(path: Path) -> list[FrameEntry]:
    """Read and check frames.jsonl."""
    entries: list[FrameEntry] = []
    for where, doc in _read_jsonl(path):
        index = _int_field(where, doc, "index")
        if entries and index <= entries[-1].index:
            raise BadRecording(where, f"index {index} does not follow {entries[-1].index}")
        mode = doc.get("mode")
        if mode not in MODES:
            raise BadRecording(where, f"'mode' must be one of {', '.join(MODES)}, got {mode!r}")
        optional = {
            k: _int_field(where, doc, k) if k in doc else None
            for k in ("gray_device_ns", "depth_device_ns", "after_stamp_ns", "after_device_ns")
        }
        entries.append(
            FrameEntry(
                index,
                _int_field(where, doc, "gray_stamp_ns"),
                _int_field(where, doc, "depth_stamp_ns"),
                str(mode),
                **optional,
                gray_exposure=_positive_field(where, doc, "gray_exposure", 1.0),
                pair_units_per_dn=_positive_field(where, doc, "pair_units_per_dn", 1.0)
                if "pair_units_per_dn" in doc
                else None,
            )
        )
    if not entries:
        raise BadRecording(path, "no frames")
    return entries


def _vec3(where: str, value: object, key: str) -> tuple[float, float, float]:
    if not (
        isinstance(value, list)
        and len(value) == 3
        and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
    ):
        raise BadRecording(where, f"{key!r} must be a list of 3 numbers, got {value!r}")
    return (float(value[0]), float(value[1]), float(value[2]))


def parse_truth(path: Path) -> dict[int, Truth]:
    """Read truth.jsonl (an absent file means no truth)."""
    if not path.exists():
        return {}
    truth: dict[int, Truth] = {}
    for where, doc in _read_jsonl(path):
        index = _int_field(where, doc, "index")
        markers = doc.get("markers")
        if not isinstance(markers, list):
            raise BadRecording(where, "'markers' must be a list")
        ms = []
        for m in markers:
            if not isinstance(m, dict):
                raise BadRecording(where, "each marker must be an object")
            ms.append(
                MarkerTruth(
                    _vec3(where, m.get("entry_point_mm"), "entry_point_mm"),
                    _vec3(where, m.get("normal"), "normal"),
                )
            )
        ds = []
        for d in doc.get("distractors", []) or []:
            if not isinstance(d, dict):
                raise BadRecording(where, "each distractor must be an object")
            ds.append(
                DistractorTruth(
                    str(d.get("kind", "unknown")),
                    _vec3(where, d.get("centre_mm"), "centre_mm"),
                    _vec3(where, d.get("normal"), "normal"),
                )
            )
        truth[index] = Truth(tuple(ms), tuple(ds))
    return truth


def truth_json(index: int, truth: Truth) -> dict[str, Any]:
    """The truth.jsonl line for one frame."""
    return {
        "index": index,
        "markers": [
            {"entry_point_mm": list(m.entry_point_mm), "normal": list(m.normal)}
            for m in truth.markers
        ],
        "distractors": [
            {"kind": d.kind, "centre_mm": list(d.centre_mm), "normal": list(d.normal)}
            for d in truth.distractors
        ],
    }


# --- images --------------------------------------------------------------------------------------
_BITS = {np.dtype(np.uint8): "8-bit", np.dtype(np.uint16): "16-bit"}


def read_image(path: Path, dtype: type | tuple[type, ...], shape: tuple[int, int]) -> np.ndarray:
    """Read one PNG and check it is single-channel ``dtype`` (or one of them) of ``shape``."""
    if not path.exists():
        raise BadRecording(path, "missing file")
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise BadRecording(path, "not a readable PNG image")
    allowed = [np.dtype(d) for d in (dtype if isinstance(dtype, tuple) else (dtype,))]
    if image.ndim != 2:
        raise BadRecording(path, f"expected one channel, got {image.shape[2]} channels")
    if image.dtype not in allowed:
        want = " or ".join(_BITS[d] for d in allowed)
        raise BadRecording(
            path, f"expected a {want} image, got {_BITS.get(image.dtype, image.dtype)}"
        )
    if image.shape != shape:
        raise BadRecording(
            path,
            f"size {image.shape[1]}x{image.shape[0]} does not match "
            f"camera.json's {shape[1]}x{shape[0]}",
        )
    return image


def _write_png(path: Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image):
        raise OSError(f"{path}: could not write PNG")


# --- reading and writing whole takes ------------------------------------------------------------
class Take:
    """A take on disk, checked when opened; frames are read (and checked) on demand."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise BadRecording(self.root, "not a directory")
        self.intrinsics, self.camera_id = parse_camera_json(self.root / CAMERA_JSON)
        self.entries = parse_frames(self.root / FRAMES_JSONL)
        self.truth = parse_truth(self.root / TRUTH_JSONL)

    def __len__(self) -> int:
        return len(self.entries)

    def gray(self, i: int) -> GrayFrame:
        """The gray frame of the i-th entry (position in frames.jsonl, not its index)."""
        e = self.entries[i]
        image = read_image(self.root / gray_name(e.index), np.uint8, self.intrinsics.shape)
        return GrayFrame(
            image,
            e.index,
            e.gray_stamp_ns,
            e.mode,
            e.gray_device_ns,
            self.truth.get(e.index),
            e.gray_exposure,
        )

    def depth(self, i: int) -> DepthFrame:
        """The depth frame of the i-th entry, with its after-image when the take holds one."""
        e = self.entries[i]
        depth = read_image(self.root / depth_name(e.index), np.uint16, self.intrinsics.shape)
        after = None
        if e.after_stamp_ns is not None:
            image = read_image(self.root / after_name(e.index), np.uint8, self.intrinsics.shape)
            after = GrayFrame(
                image, e.index, e.after_stamp_ns, e.mode, e.after_device_ns, None, e.gray_exposure
            )
        return DepthFrame(
            depth,
            e.index,
            e.depth_stamp_ns,
            e.mode,
            e.depth_device_ns,
            self.truth.get(e.index),
            after,
            self._pair(e),
        )

    def _pair(self, e: FrameEntry) -> tuple[np.ndarray, np.ndarray] | None:
        """Frame ``e``'s IR pair in DN (float32), where the take holds one."""
        if e.pair_units_per_dn is None:
            return None
        units = e.pair_units_per_dn
        left, right = (
            # In float64 first: the mean of n 8-bit frames, k / n, then comes back as the
            # float32 the source delivered (k / n rounded once).
            (
                read_image(self.root / name, (np.uint8, np.uint16), self.intrinsics.shape) / units
            ).astype(np.float32)
            for name in pair_names(e.index)
        )
        return left, right


class TakeWriter:
    """Writes a take frame by frame. Each line is flushed, so a crash loses at most one frame.

    Refuses to write into a directory that already holds a take.
    """

    def __init__(self, root: str | Path, intrinsics: Intrinsics, camera_id: str) -> None:
        self.root = Path(root)
        if (self.root / FRAMES_JSONL).exists() or (self.root / CAMERA_JSON).exists():
            raise FileExistsError(f"{self.root}: already holds a take; choose another --out")
        self.root.mkdir(parents=True, exist_ok=True)
        self.intrinsics = intrinsics
        (self.root / CAMERA_JSON).write_text(
            json.dumps(camera_json(intrinsics, camera_id), indent=2) + "\n"
        )
        self._frames: IO[str] = (self.root / FRAMES_JSONL).open("w", encoding="utf-8")
        self._truth: IO[str] | None = None
        self.count = 0

    def write(self, index: int, gray: GrayFrame, depth: DepthFrame) -> None:
        """Append frame ``index`` (gray and depth of one acquisition)."""
        _write_png(self.root / gray_name(index), gray.image)
        _write_png(self.root / depth_name(index), depth.depth)
        line = {
            "index": index,
            "gray_stamp_ns": gray.stamp_ns,
            "depth_stamp_ns": depth.stamp_ns,
            "mode": depth.mode,
        }
        if gray.device_ns is not None:
            line["gray_device_ns"] = gray.device_ns
        if depth.device_ns is not None:
            line["depth_device_ns"] = depth.device_ns
        if gray.exposure != 1.0:
            line["gray_exposure"] = gray.exposure
        if depth.after is not None:
            _write_png(self.root / after_name(index), depth.after.image)
            line["after_stamp_ns"] = depth.after.stamp_ns
            if depth.after.device_ns is not None:
                line["after_device_ns"] = depth.after.device_ns
        if depth.pair is not None:
            for name, image in zip(pair_names(index), depth.pair, strict=True):
                units = np.rint(np.asarray(image, np.float64) * PAIR_UNITS_PER_DN)
                _write_png(self.root / name, np.clip(units, 0, 65535).astype(np.uint16))
            line["pair_units_per_dn"] = PAIR_UNITS_PER_DN
        self._frames.write(json.dumps(line) + "\n")
        self._frames.flush()
        # The format keeps one truth per frame: the depth step's, which fixes the 3D geometry.
        if depth.truth is not None:
            if self._truth is None:
                self._truth = (self.root / TRUTH_JSONL).open("w", encoding="utf-8")
            self._truth.write(json.dumps(truth_json(index, depth.truth)) + "\n")
            self._truth.flush()
        self.count += 1

    def close(self) -> None:
        """Close the files (idempotent)."""
        for f in (self._frames, self._truth):
            if f is not None and not f.closed:
                f.close()

    def __enter__(self) -> TakeWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
