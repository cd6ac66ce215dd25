"""Camera drivers behind one contract (:class:`~ringlocd.drivers.base.Camera`).

:func:`camera_for_url` is the one factory: it picks the backend by URL scheme and imports it lazily,
so the hardware stack (depthai, pyusb) is only imported when an ``oak://`` camera is asked for.
"""

from __future__ import annotations

from dataclasses import replace

from ringlocd.clock import Clock
from ringlocd.drivers.base import Camera
from ringlocd.drivers.faults import FAULT_KEYS, FaultParams, FaultyCamera
from ringlocd.drivers.urls import SourceUrl, parse_source_url, typed_params
from ringlocd.errors import ConfigError

__all__ = ["SCHEMES", "Camera", "camera_for_url"]

SCHEMES = ("sim", "replay", "oak")


def camera_for_url(url: str, *, clock: Clock | None = None) -> Camera:
    """Build (but do not open) the camera for ``url``.

    ``sim://?seed=..&rings=..`` (see SimParams), ``replay:///abs/path/to/take[?pace=recorded|fast]``,
    ``oak://[device-id]``. ``clock`` overrides the source's clock (tests pass a VirtualClock).
    Any of them takes the fault-injection parameters (drivers/faults.py): the camera then comes
    wrapped in a FaultyCamera. Raises ConfigError for an unknown scheme or a bad parameter.
    """
    source = parse_source_url(url)
    faults = {k: v for k, v in source.params.items() if k in FAULT_KEYS}
    if not faults:
        return _camera(source, clock)
    rest = replace(source, params={k: v for k, v in source.params.items() if k not in faults})
    plan = typed_params(replace(source, params=faults), FaultParams)
    inner = _camera(rest, clock)
    # On the camera's own clock: a sim on clock=virtual keeps virtual time whatever it is given.
    return FaultyCamera(inner, plan, inner.clock)


def _camera(source: SourceUrl, clock: Clock | None) -> Camera:
    """The source's own camera (without faults)."""
    url = source.url
    if source.scheme == "sim":
        from ringlocd.drivers.sim.camera import SimCamera
        from ringlocd.drivers.sim.params import SimParams

        return SimCamera(url, typed_params(source, SimParams), clock)
    if source.scheme == "replay":
        from ringlocd.drivers.replay import ReplayCamera, ReplayParams

        return ReplayCamera(url, source.location, typed_params(source, ReplayParams), clock)
    if source.scheme == "oak":
        from ringlocd.drivers.oak.camera import OakCamera

        if source.params:
            raise ConfigError(
                f"source {url!r}: oak:// takes no parameters, got "
                f"{', '.join(sorted(source.params))}"
            )
        return OakCamera(url, source.location)
    raise ConfigError(
        f"source {url!r}: unknown scheme {source.scheme!r}; expected one of "
        f"{', '.join(s + '://' for s in SCHEMES)}"
    )
