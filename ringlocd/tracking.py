"""Stable ring ids across frames: nearest-neighbour association of entry points (pure, no clock)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ringlocd.pipeline.types import RingPose

GATE_MM = 10.0  # rings are 24 mm wide and at least 48 mm apart: 10 mm cannot swap two of them
KEEP_FRAMES = 10  # a ring unseen for this many frames loses its id


@dataclass
class _Track:
    id: int
    position: np.ndarray
    missed: int = 0


class RingTracker:
    """Gives each located ring an id that persists while it keeps being seen near its last place.

    Breathing moves rings by a few mm per second; the gate is wider than that and narrower than the
    distance between two rings. Association is greedy by distance, ties broken by id, so the same
    sequence of frames always gives the same ids.
    """

    def __init__(self, gate_mm: float = GATE_MM, keep_frames: int = KEEP_FRAMES) -> None:
        self.gate_mm = gate_mm
        self.keep_frames = keep_frames
        self._tracks: list[_Track] = []
        self._next_id = 1

    def update(self, markers: tuple[RingPose, ...]) -> list[int]:
        """Ids for ``markers`` (in their order); unmatched markers start new tracks."""
        pts = [np.array(m.entry_point_mm) for m in markers]
        pairs = sorted(
            (float(np.linalg.norm(p - t.position)), t.id, i, k)
            for i, p in enumerate(pts)
            for k, t in enumerate(self._tracks)
        )
        ids: list[int | None] = [None] * len(pts)
        taken: set[int] = set()
        for dist, _, i, k in pairs:
            if dist > self.gate_mm:
                break
            if ids[i] is not None or k in taken:
                continue
            ids[i] = self._tracks[k].id
            taken.add(k)
            self._tracks[k].position = pts[i]
            self._tracks[k].missed = 0
        for k, t in enumerate(self._tracks):
            if k not in taken:
                t.missed += 1
        self._tracks = [t for t in self._tracks if t.missed <= self.keep_frames]
        out = []
        for i, ident in enumerate(ids):
            if ident is None:
                ident = self._next_id
                self._next_id += 1
                self._tracks.append(_Track(ident, pts[i]))
            out.append(ident)
        return out
