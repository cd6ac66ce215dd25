"""Source URLs: one string picks the camera, as ``serial_for_url`` does for pyserial.

``sim://?seed=1&rings=2``, ``replay:///abs/path/to/take?pace=fast``, ``oak://`` or
``oak://<device-id>``. Query parameters are typed by a frozen dataclass per backend; an unknown or
malformed parameter raises ConfigError naming the parameter, its value and the URL.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, TypeVar
from urllib.parse import parse_qsl, unquote, urlsplit

from ringlocd.errors import ConfigError

T = TypeVar("T")


@dataclass(frozen=True)
class SourceUrl:
    """A parsed source URL: scheme, location (host or path) and raw query parameters."""

    url: str
    scheme: str
    location: str
    params: dict[str, str]


def parse_source_url(url: str) -> SourceUrl:
    """Split ``url`` into scheme, location and parameters; a repeated parameter is an error."""
    parts = urlsplit(url)
    if not parts.scheme or "://" not in url:
        raise ConfigError(f"source {url!r}: expected a URL such as sim://, replay:///path, oak://")
    # replay:///abs/path has an empty host; replay://rel/path would hide "rel" in the host.
    location = unquote(parts.netloc + parts.path) if parts.scheme == "replay" else parts.netloc
    params: dict[str, str] = {}
    for key, value in parse_qsl(parts.query, keep_blank_values=True, strict_parsing=False):
        if key in params:
            raise ConfigError(f"source {url!r}: parameter {key!r} given twice")
        params[key] = value
    return SourceUrl(url=url, scheme=parts.scheme, location=location, params=params)


# Spec dataclasses use postponed annotations, so field types arrive as their names.
_KINDS: dict[str, type] = {"int": int, "float": float, "bool": bool, "str": str}


def _convert(url: str, key: str, raw: str, kind: Any) -> Any:
    try:
        if kind is bool:
            if raw.lower() in ("1", "true", "yes", "on"):
                return True
            if raw.lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError(raw)
        if kind is int:
            return int(raw)
        if kind is float:
            value = float(raw)
            if value != value or value in (float("inf"), float("-inf")):
                raise ValueError(raw)
            return value
        return str(raw)
    except ValueError:
        name = getattr(kind, "__name__", str(kind))
        raise ConfigError(
            f"source {url!r}: parameter {key}={raw!r} is not a valid {name}"
        ) from None


def typed_params(source: SourceUrl, spec: type[T]) -> T:
    """Build the frozen dataclass ``spec`` from the URL's parameters.

    Each field may carry ``metadata={"range": (lo, hi)}`` (inclusive) or ``{"choices": (...)}``.
    """
    fields = {f.name: f for f in dataclasses.fields(spec)}  # type: ignore[arg-type]
    unknown = sorted(set(source.params) - set(fields))
    if unknown:
        raise ConfigError(
            f"source {source.url!r}: unknown parameter {unknown[0]!r}; "
            f"{source.scheme}:// accepts {', '.join(sorted(fields))}"
        )
    values: dict[str, Any] = {}
    for key, raw in source.params.items():
        field = fields[key]
        kind = _KINDS.get(str(field.type), field.type)
        value = _convert(source.url, key, raw, kind)
        lo_hi = field.metadata.get("range")
        if lo_hi is not None and not (lo_hi[0] <= value <= lo_hi[1]):
            raise ConfigError(
                f"source {source.url!r}: parameter {key}={raw} is outside {lo_hi[0]}..{lo_hi[1]}"
            )
        choices = field.metadata.get("choices")
        if choices is not None and value not in choices:
            raise ConfigError(
                f"source {source.url!r}: parameter {key}={raw!r} "
                f"must be one of {', '.join(choices)}"
            )
        values[key] = value
    return spec(**values)
