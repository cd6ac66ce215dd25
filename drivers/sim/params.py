"""Parameters of ``sim://`` URLs, typed and range-checked (see drivers/urls.py)."""

from __future__ import annotations

from dataclasses import dataclass, field

from ringlocd.drivers.sim.variation import ImagingParams


@dataclass(frozen=True)
class SimParams(ImagingParams):
    """Everything a ``sim://?key=value&...`` URL can set. Defaults give one ring at 400 mm.

    The fault-injection parameters come from FaultParams (drivers/faults.py), the imaging
    variation (blur, light, sensor, ring and skin, depth artefacts) from ImagingParams
    (drivers/sim/variation.py).
    """

    seed: int = field(default=0, metadata={"range": (0, 2**31 - 1)})
    rings: int = field(default=1, metadata={"range": (0, 6)})
    distance_mm: float = field(default=400.0, metadata={"range": (200.0, 1000.0)})
    tilt_deg: float = field(default=0.0, metadata={"range": (0.0, 70.0)})
    lux: float = field(default=300.0, metadata={"range": (0.0, 2000.0)})
    surround: bool = True
    distractors: int = field(default=0, metadata={"range": (0, 4)})
    breathing_mm: float = field(default=0.0, metadata={"range": (0.0, 20.0)})
    breathing_hz: float = field(default=0.25, metadata={"range": (0.05, 2.0)})
    radius_mm: float = field(default=200.0, metadata={"range": (120.0, 400.0)})
    # A phantom file (ringlocd/phantom.py): its rings on a flat plate, placed as the file says,
    # instead of `rings` on a body (tilt_deg and distance_mm pose the plate; no distractors).
    phantom: str = ""
    # real: captures take their mode's acquisition time on the wall clock (like the device);
    # virtual: stamps advance by the same times but nothing waits (records, benches, tests).
    clock: str = field(default="real", metadata={"choices": ("real", "virtual")})
