"""Zenoh key expressions and message schemas: the one place that names them.

Every key lives under ``ringloc/<camera_id>/``. The navigation UI subscribes to
``ringloc/*/poses``; ops tooling queries ``health``, ``latency`` and ``mode``.
"""

from __future__ import annotations

import json
from importlib import resources
from typing import TYPE_CHECKING, Any

from ringlocd.errors import ConfigError

if TYPE_CHECKING:  # only an annotation: the key names must not load the pipeline
    from ringlocd.pipeline.types import FrameResult

ROOT = "ringloc"
POSES_SCHEMA = "ringloc.poses/1"
HEALTH_SCHEMA = "ringloc.health/1"
LATENCY_SCHEMA = "ringloc.latency/1"
MODE_SCHEMA = "ringloc.mode/1"
STATES = ("starting", "ok", "degraded", "camera_offline", "stopping")
# The JSON Schema (draft 2020-12) of each message, shipped in ringlocd/schemas/; tests validate
# every message a running daemon publishes or answers against them.
SCHEMA_FILES = {
    POSES_SCHEMA: "poses.schema.json",
    HEALTH_SCHEMA: "health.schema.json",
    LATENCY_SCHEMA: "latency.schema.json",
    MODE_SCHEMA: "mode.schema.json",
}


def json_schema(name: str) -> dict[str, Any]:
    """The JSON Schema of a message: ``poses`` or ``ringloc.poses/1`` (and so on)."""
    wanted = name if name in SCHEMA_FILES else f"{ROOT}.{name}/1"
    if wanted not in SCHEMA_FILES:
        names = ", ".join(n.split(".")[1].split("/")[0] for n in SCHEMA_FILES)
        raise ConfigError(f"no message schema {name!r}; there are {names}")
    text = (resources.files("ringlocd") / "schemas" / SCHEMA_FILES[wanted]).read_text("utf-8")
    doc: dict[str, Any] = json.loads(text)
    return doc


def key(camera_id: str, leaf: str) -> str:
    """``ringloc/<camera_id>/<leaf>``; ``camera_id`` may be ``*`` in subscriptions."""
    return f"{ROOT}/{camera_id}/{leaf}"


def poses_message(
    *,
    camera_id: str,
    seq: int,
    mode: str,
    gray_ns: int,
    depth_ns: int,
    ready_ns: int,
    published_ns: int,
    result: FrameResult,
    ids: list[int],
    latency_ms: dict[str, float],
) -> dict[str, Any]:
    """The ``poses`` message for one processed frame (schema ringloc.poses/1).

    ``ready_ns`` is when the depth frame reached the daemon (CLOCK_REALTIME), so a subscriber on
    the same clock can measure end-to-end latency; ``gray``/``depth`` are the frames' own stamps.
    """
    d = result.as_dict()
    markers = [
        {
            "id": i,
            "entry_point_mm": m["entry_point_mm"],
            "normal": m["normal"],
            "top_centre_mm": m["top_centre_mm"],
            "quality": m["quality"],
            # The entry point's covariance (mm^2, camera frame) and its 95 % radius.
            "cov_mm2": m["cov_mm2"],
            "r95_mm": m["r95_mm"],
        }
        for i, m in zip(ids, d["markers"], strict=True)
    ]
    return {
        "schema": POSES_SCHEMA,
        "camera_id": camera_id,
        "seq": seq,
        "mode": mode,
        "stamps_ns": {
            "gray": gray_ns,
            "depth": depth_ns,
            "ready": ready_ns,
            "published": published_ns,
        },
        "frame_id": f"{camera_id}_optical",
        "markers": markers,
        "rejected": d["rejected"],
        "latency_ms": latency_ms,
    }
