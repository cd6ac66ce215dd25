"""OpenIGTLink messages of the bridge: what one ``poses`` message and one health state become.

The wire format is pyigtl's (MIT): its header, CRC-64 and the TRANSFORM and POINT bodies. pyigtl
has no STATUS message and cannot pack a POINT message without points, so those two bodies are
written here, on pyigtl's ``MessageBase`` (it still packs the header and the CRC). Every message
uses header version 1, which is OpenIGTLink protocol version 2: what Slicer's OpenIGTLinkIF and
the reference C++ library 1.x read.

Names (OpenIGTLink device names are at most 20 bytes):

- ``Ring<id>ToCamera``: one TRANSFORM per located ring. Translation: the entry point in mm, camera
  optical frame (x right, y down, z forward). Rotation: its z axis is the ring's normal (from the
  skin toward the camera); its x axis is the camera's x projected onto the ring plane.
- ``RingEntryPoints``: one POINT per frame, every located ring, named ``Ring<id>``.
- ``<camera_id>``: the STATUS of that camera's daemon.

With ``--camera-id '*'`` (several cameras) the names carry the camera id: ``Ring<id>To<camera_id>``
and ``<camera_id>EntryPoints``.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyigtl
from pyigtl.messages import CRC64

from ringlocd.modes import MODES

HEADER = struct.Struct(">H12s20sIIQQ")  # version, type, device, seconds, fraction, body size, CRC
HEADER_SIZE = HEADER.size  # 58
NAME_BYTES = 20
MAX_ID = 999_999  # ring ids up to 6 digits keep Ring<id>ToCamera within NAME_BYTES
# A client only sends queries (GET_*, STT_*, STP_*) or small messages; an image or a mesh has no
# business arriving here, and a bigger body is a corrupt header.
MAX_CLIENT_BODY = 64 * 1024
# Every message type of protocol versions 2 and 3; GET_/STT_/STP_/RTS_ prefixes are queries,
# their answers and stream control.
KNOWN_TYPES = frozenset(
    {
        "BIND", "CAPABILITY", "COLORT", "COMMAND", "IMAGE", "IMGMETA", "LBMETA", "NDARRAY",
        "POINT", "POLYDATA", "POSITION", "QTDATA", "QTRANS", "RTS_COMMAND", "SENSOR", "STATUS",
        "STRING", "TDATA", "TRAJ", "TRANSFORM", "VIDEO", "VIDEOMETA",
    }
)  # fmt: skip
PREFIXES = ("GET_", "STT_", "STP_", "RTS_")

# STATUS codes (OpenIGTLink igtl_status.h).
OK, TIME_OUT, NOT_READY, NOT_PRESENT, SHUT_DOWN = 1, 7, 13, 16, 19
# The daemon's health states; "degraded" still publishes gated poses, so it stays OK with its
# reason (OpenIGTLink has no warning code).
STATE_CODES = {
    "ok": OK,
    "degraded": OK,
    "starting": NOT_READY,
    "camera_offline": NOT_PRESENT,
    "stopping": SHUT_DOWN,
}


class ProtocolError(Exception):
    """What a client sent is not OpenIGTLink we accept; the connection is closed."""


@dataclass(frozen=True)
class Status:
    """One STATUS: an OpenIGTLink code, a short name (at most 20 bytes) and the reason."""

    code: int
    name: str
    text: str


def status_of_health(health: dict[str, Any]) -> Status:
    """The STATUS of a ``ringloc.health/1`` document."""
    state = str(health.get("state", ""))
    reason = health.get("reason")
    return Status(STATE_CODES.get(state, NOT_READY), state or "unknown", str(reason or ""))


def cycle_s(mode: str) -> float:
    """How often a daemon in ``mode`` publishes poses (its acquisition cycle)."""
    row = MODES.get(mode)
    return row.cycle_s if row is not None else max(m.cycle_s for m in MODES.values())


@dataclass(frozen=True)
class Names:
    """The device names for one camera."""

    camera_id: str
    several: bool  # --camera-id '*': names carry the camera id

    def transform(self, ring_id: int) -> str:
        return f"Ring{ring_id}To{self.camera_id if self.several else 'Camera'}"

    @property
    def points(self) -> str:
        return f"{self.camera_id}EntryPoints" if self.several else "RingEntryPoints"

    @property
    def status(self) -> str:
        return self.camera_id

    def too_long(self) -> str | None:
        """The first name over 20 bytes (with a 6-digit ring id), if any."""
        for name in (self.transform(MAX_ID), self.points, self.status):
            if len(name.encode()) > NAME_BYTES:
                return name
        return None


class StatusMessage(pyigtl.MessageBase):
    """OpenIGTLink STATUS: code, subcode, error name (20 bytes), status string (0-terminated)."""

    BODY = struct.Struct(">Hq20s")

    def __init__(self, status: Status, timestamp: float, device_name: str) -> None:
        super().__init__(timestamp=timestamp, device_name=device_name)
        self._message_type = "STATUS"
        self.status = status
        self._valid_message = True

    def _pack_content(self) -> bytes:
        name = self.status.name.encode()[:NAME_BYTES]
        return self.BODY.pack(self.status.code, 0, name) + self.status.text.encode() + b"\0"


class EmptyPointMessage(pyigtl.MessageBase):
    """A POINT message with no points: this frame located no ring."""

    def __init__(self, timestamp: float, device_name: str) -> None:
        super().__init__(timestamp=timestamp, device_name=device_name)
        self._message_type = "POINT"
        self._valid_message = True


def ring_matrix(entry_mm: list[float], normal: list[float]) -> np.ndarray:
    """The 4x4 ring-to-camera transform: z along the normal, x the camera x in the ring plane."""
    z = np.asarray(normal, dtype=np.float64)
    z /= np.linalg.norm(z)
    # Camera x projected onto the plane; camera y where x is (nearly) along the normal.
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = ref - z * float(ref @ z)
    x /= np.linalg.norm(x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2] = x, np.cross(z, x), z
    m[:3, 3] = entry_mm
    return m


def stamp_s(poses: dict[str, Any]) -> float:
    """The frame's own time in seconds (CLOCK_REALTIME): the end of the depth exposure."""
    return int(poses["stamps_ns"]["depth"]) / 1e9


def frame_messages(poses: dict[str, Any], names: Names) -> tuple[list[bytes], bytes]:
    """The packed TRANSFORMs (rings with a normal) and the POINT of one ``poses`` message."""
    ts = stamp_s(poses)
    transforms = [
        pyigtl.TransformMessage(
            ring_matrix(m["entry_point_mm"], m["normal"]),
            timestamp=ts,
            device_name=names.transform(int(m["id"])),
        ).pack()
        for m in poses["markers"]
        if m.get("normal") is not None  # the traditional baseline has none: POINT only
    ]
    if not poses["markers"]:
        return transforms, EmptyPointMessage(ts, names.points).pack()
    diameters = [
        2.0 * float(m["r95_mm"]) if m.get("r95_mm") is not None else 0.0 for m in poses["markers"]
    ]
    point = pyigtl.PointMessage(
        positions=[m["entry_point_mm"] for m in poses["markers"]],
        names=[f"Ring{int(m['id'])}" for m in poses["markers"]],
        groups="ringloc",
        owners=names.camera_id[:NAME_BYTES],
        rgba_colors=[0, 200, 0, 255],
        # The point's diameter is its 95 % uncertainty sphere (2 x r95_mm), 0 when unknown.
        diameters=diameters,
        timestamp=ts,
        device_name=names.points,
    )
    return transforms, point.pack()


def status_message(status: Status, device_name: str, timestamp: float) -> bytes:
    """One packed STATUS message."""
    return bytes(StatusMessage(status, timestamp, device_name).pack())


@dataclass(frozen=True)
class Incoming:
    """One whole message a client sent."""

    type: str
    device: str
    body: bytes


def _text(raw: bytes, what: str) -> str:
    text = raw.rstrip(b"\0")
    if b"\0" in text:
        raise ProtocolError(f"{what} has bytes after its end")
    try:
        return text.decode("ascii" if what == "message type" else "utf-8")
    except UnicodeDecodeError:
        raise ProtocolError(f"{what} is not text: {raw[:20]!r}") from None


def parse_header(header: bytes) -> tuple[str, str, int, int]:
    """Type, device name, body size and CRC of a 58-byte header; ProtocolError if malformed."""
    version, type_raw, device_raw, _sec, _frac, size, crc = HEADER.unpack(header)
    if version not in (1, 2, 3):
        raise ProtocolError(f"header version {version} (1 to 3 are OpenIGTLink)")
    kind = _text(type_raw, "message type")
    if not kind or not all(c.isupper() or c.isdigit() or c == "_" for c in kind):
        raise ProtocolError(f"message type {kind!r} is not an OpenIGTLink type name")
    # Query names are cut to 12 bytes (GET_CAPABIL, GET_TRANS): the rest must begin a known type.
    base = kind[4:] if kind.startswith(PREFIXES) else kind
    if base not in KNOWN_TYPES and (
        len(base) < 4 or not any(t.startswith(base) for t in KNOWN_TYPES)
    ):
        raise ProtocolError(f"unknown message type {kind!r}")
    if size > MAX_CLIENT_BODY:
        raise ProtocolError(f"body of {size} bytes (a client may send at most {MAX_CLIENT_BODY})")
    return kind, _text(device_raw, "device name"), int(size), int(crc)


class Reader:
    """Reassembles a client's byte stream into whole messages, checking each one."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self._head: tuple[str, str, int, int] | None = None

    def feed(self, data: bytes) -> list[Incoming]:
        """The messages completed by ``data``; ProtocolError on the first bad one."""
        self._buf += data
        out: list[Incoming] = []
        while True:
            if self._head is None:
                if len(self._buf) < HEADER_SIZE:
                    return out
                self._head = parse_header(bytes(self._buf[:HEADER_SIZE]))
                del self._buf[:HEADER_SIZE]
            kind, device, size, crc = self._head
            if len(self._buf) < size:
                return out
            body = bytes(self._buf[:size])
            del self._buf[:size]
            self._head = None
            if CRC64(body) != crc:
                raise ProtocolError(f"{kind} from {device!r}: CRC mismatch")
            out.append(Incoming(kind, device, body))


def _vec3(value: Any, where: str) -> list[float]:
    if (
        not isinstance(value, list)
        or len(value) != 3
        or not all(isinstance(v, int | float) and math.isfinite(v) for v in value)
    ):
        raise ValueError(f"{where} is not 3 finite numbers: {str(value)[:60]}")
    return [float(v) for v in value]


def check_poses(doc: Any) -> None:
    """ValueError naming the first field of a ``poses`` message the bridge cannot use.

    The bridge converts what arrives on ``ringloc/<id>/poses``; a message that is not what the
    daemon sends (another publisher, a future schema) must not reach a navigation client.
    """
    if not isinstance(doc, dict) or doc.get("schema") != "ringloc.poses/1":
        raise ValueError("not a ringloc.poses/1 message")
    depth = (
        doc.get("stamps_ns", {}).get("depth") if isinstance(doc.get("stamps_ns"), dict) else None
    )
    if not isinstance(depth, int) or depth < 0:
        raise ValueError("stamps_ns.depth is not a timestamp")
    markers = doc.get("markers")
    if not isinstance(markers, list):
        raise ValueError("markers is not a list")
    for i, m in enumerate(markers):
        if (
            not isinstance(m, dict)
            or not isinstance(m.get("id"), int)
            or not 0 <= m["id"] <= MAX_ID
        ):
            raise ValueError(f"markers[{i}].id is not a ring id of at most 6 digits")
        r95 = m.get("r95_mm")
        if r95 is not None and not (
            isinstance(r95, int | float) and math.isfinite(r95) and r95 >= 0
        ):
            raise ValueError(f"markers[{i}].r95_mm is not a finite radius")
        _vec3(m.get("entry_point_mm"), f"markers[{i}].entry_point_mm")
        if m.get("normal") is not None:
            n = _vec3(m["normal"], f"markers[{i}].normal")
            if not 0.5 < math.hypot(*n) < 1.5:
                raise ValueError(f"markers[{i}].normal is not a unit vector")
