"""Physical facts about the ring marker and its look-alikes: the one place for each dimension.

All lengths are millimetres. The ring is the white ceramic CT marker of the seed paper (section 2):
24 mm across, a 10 mm hole, 3 mm thick. Its *entry point* is the centre of its skin-side face.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class RingGeometry:
    """A flat annulus of height ``height_mm`` lying on the skin."""

    outer_diameter_mm: float = 24.0
    hole_diameter_mm: float = 10.0
    height_mm: float = 3.0
    # The radius of the rounded top edges. The marker's ceramic is specified at 0.3-0.5 mm
    # (issue 11). Sharp edges stay in the range: another maker's ring or another renderer may have
    # them, and the pose's covariance must state a range that holds the truth.
    fillet_mm: tuple[float, float] = (0.0, 0.5)

    @property
    def outer_radius_mm(self) -> float:
        return self.outer_diameter_mm / 2.0

    @property
    def hole_radius_mm(self) -> float:
        return self.hole_diameter_mm / 2.0


RING = RingGeometry()

# The black matte surround some sites stick around the ring (paper, section 2.1, step 2).
SURROUND_OUTER_RADIUS_MM = 22.0
SURROUND_THICKNESS_MM = 0.3

# Distractors the pipeline must reject by 3D geometry (issue 3, gate stage).
# A flat white sticker with a hole: the same footprint as a ring but almost no height.
STICKER_OUTER_RADIUS_MM = 12.5
STICKER_HOLE_RADIUS_MM = 5.0
STICKER_THICKNESS_MM = 0.2
# An ECG electrode: a white foam disc with a grey snap stud in the middle, no hole.
ELECTRODE_RADIUS_MM = 21.0
ELECTRODE_THICKNESS_MM = 1.0
ELECTRODE_SNAP_RADIUS_MM = 5.0
ELECTRODE_SNAP_HEIGHT_MM = 4.0
