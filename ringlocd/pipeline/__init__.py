"""The localisation pipeline: pure functions over numpy arrays (no camera, clock or network).

Stages, each in its own module, in the paper's order (sections 2.2-2.3): ``enhance``, ``detect``,
``mask``, ``cloud``, ``fit``, ``register``, ``gate``; ``refine`` runs stages 5-7 for one ROI and
``traditional`` is the section 2.1 baseline. ``locate_pair`` runs them all on one frame pair.
"""

from ringlocd.pipeline.locate import METHODS, PipelineConfig, locate_frame, locate_pair
from ringlocd.pipeline.types import Detection, FrameResult, Rejection, RingPose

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
