"""Ring ids persist across frames and new rings get new ids."""

from __future__ import annotations

from ringlocd.pipeline.types import RingPose
from ringlocd.tracking import RingTracker


def _pose(x: float, y: float) -> RingPose:
    return RingPose((x, y, 400.0), (0.0, 0.0, -1.0), (x, y, 397.0), {}, (0, 0, 1, 1))


def test_ids_follow_rings_that_move_a_little() -> None:
    t = RingTracker()
    assert t.update((_pose(0, 0), _pose(60, 0))) == [1, 2]
    assert t.update((_pose(61, 1), _pose(1, -1))) == [2, 1]  # order changed, ids did not
    assert t.update((_pose(1, 0),)) == [1]  # ring 2 missed one frame ...
    assert t.update((_pose(60, 0), _pose(1, 0), _pose(-60, 0))) == [2, 1, 3]  # ... and is back


def test_a_ring_gone_for_long_loses_its_id() -> None:
    t = RingTracker(keep_frames=2)
    t.update((_pose(0, 0),))
    for _ in range(3):
        t.update(())
    assert t.update((_pose(0, 0),)) == [2]
