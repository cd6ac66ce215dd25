"""The daemon's configuration: a TOML file, then command-line overrides, in one frozen dataclass.

Every key, with its default, is in ``systemd/ringlocd.example.toml``. An error names the key and
the reason (``[camera] mode: unknown quality mode 'x'``).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from ringlocd.errors import ConfigError
from ringlocd.modes import DEFAULT_MODE, MODES
from ringlocd.pipeline.types import DEFAULT_DETECTOR, DETECTORS

DEFAULT_LISTEN = ("tcp/127.0.0.1:7447",)


@dataclass(frozen=True)
class ZenohSettings:
    """How the daemon joins the Zenoh network."""

    mode: str = "peer"
    listen: tuple[str, ...] = DEFAULT_LISTEN
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    config_file: str = ""  # a Zenoh JSON5 file (TLS, ACL, routers); the keys above override it
    config: dict[str, Any] = field(default_factory=dict)  # more Zenoh keys, by path
    log_level: str = "warn"  # Zenoh's own log, to stderr (the journal); RUST_LOG overrides it


@dataclass(frozen=True)
class DaemonConfig:
    """Everything ``ringlocd run`` needs."""

    source: str = "sim://"
    camera_id: str = "cam0"
    mode: str = DEFAULT_MODE
    # Steer the exposure between acquisitions from the rings' own level (ringlocd/exposure.py).
    auto_exposure: bool = True
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    preview: bool = False
    preview_hz: float = 1.0
    stats_interval_s: float = 10.0
    latency_window: int = 200
    backoff_initial_s: float = 0.5
    backoff_max_s: float = 10.0
    # Pool threads one frame's localisation may use beside the calling thread (which detects on
    # the original image while the pool does the enhanced one).
    workers: int = 2
    # Worker processes for the rings; 0 (the default) runs them on the threads above. Most
    # per-ring work is Python holding the GIL, so threads barely overlap it: on 2 cores, 4 rings
    # took 67-103 ms p50 on 2 threads and 44-63 ms on 2 processes (bench latency, interleaved).
    # Each worker costs about a second at start and about 120 MB of its own (README,
    # Configuration): two fit in the unit's MemoryMax=1G on the simulated camera (761 MB PSS).
    processes: int = 0
    detector: str = DEFAULT_DETECTOR
    model: str = ""  # an ONNX file for the onnx detector; empty: the model shipped in the package


ZENOH_LOG_LEVELS = ("trace", "debug", "info", "warn", "error", "off")

# section -> key -> (attribute path, type)
_SCHEMA: dict[str, dict[str, tuple[str, type]]] = {
    "camera": {
        "source": ("source", str),
        "id": ("camera_id", str),
        "mode": ("mode", str),
        "auto_exposure": ("auto_exposure", bool),
    },
    "zenoh": {
        "mode": ("zenoh.mode", str),
        "listen": ("zenoh.listen", list),
        "connect": ("zenoh.connect", list),
        "multicast_scouting": ("zenoh.multicast_scouting", bool),
        "config_file": ("zenoh.config_file", str),
        "config": ("zenoh.config", dict),
        "log_level": ("zenoh.log_level", str),
    },
    "preview": {"enabled": ("preview", bool), "rate_hz": ("preview_hz", float)},
    "stats": {"interval_s": ("stats_interval_s", float), "latency_window": ("latency_window", int)},
    "recovery": {
        "backoff_initial_s": ("backoff_initial_s", float),
        "backoff_max_s": ("backoff_max_s", float),
    },
    "pipeline": {
        "workers": ("workers", int),
        "processes": ("processes", int),
        "detector": ("detector", str),
        "model": ("model", str),
    },
}


def _typed(where: str, value: Any, kind: type) -> Any:
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if kind is list and isinstance(value, list):
        if not all(isinstance(v, str) for v in value):
            raise ConfigError(f"{where}: expected a list of strings, got {value!r}")
        return tuple(value)
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        raise ConfigError(
            f"{where}: expected {kind.__name__}, got {type(value).__name__} {value!r}"
        )
    return value


def _set(cfg: DaemonConfig, path: str, value: Any) -> DaemonConfig:
    if path.startswith("zenoh."):
        return replace(cfg, zenoh=replace(cfg.zenoh, **{path[6:]: value}))
    return replace(cfg, **{path: value})


def load_config(path: str | Path | None, **overrides: Any) -> DaemonConfig:
    """Read ``path`` (if given), apply non-None ``overrides`` (attribute names), and validate."""
    cfg = DaemonConfig()
    if path is not None:
        p = Path(path)
        try:
            doc = tomllib.loads(p.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ConfigError(f"{p}: config file not found") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{p}: cannot read: {exc}") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{p}: bad TOML: {exc}") from None
        for section, table in doc.items():
            if section not in _SCHEMA:
                raise ConfigError(
                    f"{p}: unknown section [{section}]; expected one of {', '.join(_SCHEMA)}"
                )
            if not isinstance(table, dict):
                raise ConfigError(f"{p}: [{section}] must be a table")
            for k, v in table.items():
                if k not in _SCHEMA[section]:
                    raise ConfigError(
                        f"{p}: [{section}] unknown key {k!r}; expected one of "
                        f"{', '.join(_SCHEMA[section])}"
                    )
                attr, kind = _SCHEMA[section][k]
                cfg = _set(cfg, attr, _typed(f"{p}: [{section}] {k}", v, kind))
    for attr, value in overrides.items():
        if value is not None:
            cfg = _set(cfg, attr, tuple(value) if isinstance(value, list) else value)
    validate(cfg)
    return cfg


def validate(cfg: DaemonConfig) -> None:
    """Raise ConfigError naming the first value that cannot work."""
    if cfg.mode not in MODES:
        raise ConfigError(
            f"[camera] mode: unknown quality mode {cfg.mode!r}; expected one of {', '.join(MODES)}"
        )
    if not cfg.camera_id or not all(c.isalnum() or c in "-_" for c in cfg.camera_id):
        raise ConfigError(
            f"[camera] id: {cfg.camera_id!r} must be letters, digits, - or _ "
            "(it becomes a Zenoh key segment)"
        )
    if cfg.zenoh.mode not in ("peer", "client", "router"):
        raise ConfigError(f"[zenoh] mode: {cfg.zenoh.mode!r} must be peer, client or router")
    if cfg.zenoh.log_level not in ZENOH_LOG_LEVELS:
        raise ConfigError(
            f"[zenoh] log_level: {cfg.zenoh.log_level!r} must be one of "
            f"{', '.join(ZENOH_LOG_LEVELS)}"
        )
    for name, eps in (("listen", cfg.zenoh.listen), ("connect", cfg.zenoh.connect)):
        for ep in eps:
            if "/" not in ep:
                raise ConfigError(
                    f"[zenoh] {name}: {ep!r} is not a Zenoh endpoint such as tcp/127.0.0.1:7447"
                )
    if cfg.zenoh.config_file and not Path(cfg.zenoh.config_file).is_file():
        raise ConfigError(f"[zenoh] config_file: {cfg.zenoh.config_file} does not exist")
    for name, value, lo in (
        ("[preview] rate_hz", cfg.preview_hz, 0.01),
        ("[stats] interval_s", cfg.stats_interval_s, 0.1),
        ("[recovery] backoff_initial_s", cfg.backoff_initial_s, 0.01),
        ("[recovery] backoff_max_s", cfg.backoff_max_s, 0.01),
    ):
        if not value >= lo:
            raise ConfigError(f"{name}: {value} must be at least {lo}")
    if not 10 <= cfg.latency_window <= 100_000:
        raise ConfigError(f"[stats] latency_window: {cfg.latency_window} must be 10..100000")
    if not 1 <= cfg.workers <= 8:
        raise ConfigError(f"[pipeline] workers: {cfg.workers} must be 1..8")
    if not 0 <= cfg.processes <= 16:
        raise ConfigError(f"[pipeline] processes: {cfg.processes} must be 0..16")
    if cfg.detector not in DETECTORS:
        raise ConfigError(
            f"[pipeline] detector: {cfg.detector!r} must be one of {', '.join(DETECTORS)}"
        )
    if cfg.model and cfg.detector != "onnx":
        raise ConfigError(
            f"[pipeline] model: only the onnx detector uses a model, not {cfg.detector}"
        )
