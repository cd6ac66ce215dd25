"""The localisation pipeline: pure functions over numpy arrays (no camera, clock or network).

Stages, each in its own module, in the paper's order (sections 2.2-2.3): ``enhance``, ``detect``,
``mask``, ``cloud``, ``fit``, ``register``, ``gate``; ``refine`` runs stages 5-7 for one ROI and
``traditional`` is the section 2.1 baseline. ``locate_pair`` runs them all on one frame pair.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ringlocd.pipeline.locate import METHODS, PipelineConfig, locate_frame, locate_pair
    from ringlocd.pipeline.types import Detection, FrameResult, Rejection, RingPose

# Loaded on first use (PEP 562): a process that only needs a name from one light module (the
# OpenIGTLink bridge reads the detector names through the config) must not load Open3D and
# OpenCV, about 190 MB, with the package.
_HOME = {
    "METHODS": "locate",
    "PipelineConfig": "locate",
    "locate_frame": "locate",
    "locate_pair": "locate",
    "Detection": "types",
    "FrameResult": "types",
    "Rejection": "types",
    "RingPose": "types",
}


def __getattr__(name: str) -> Any:
    if name not in _HOME:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_HOME[name]}"), name)


__all__ = [
    "METHODS",
    "Detection",
    "FrameResult",
    "PipelineConfig",
    "Rejection",
    "RingPose",
    "locate_frame",
    "locate_pair",
]
