"""``replay:///abs/path/to/take``: plays a recorded take behind the camera contract.

Frames come back in order with their recorded stamps (re-emitted, not re-stamped), either at the
recorded pace (``pace=recorded``, the default: the gap between two frames' stamps is waited out on
the clock) or as fast as possible (``pace=fast``). ``loop=1`` starts over at the end; otherwise the
end of the take raises EndOfStream. The take's frame index is the sequence number. Replay delivers
what was recorded whatever mode is asked for; each frame says the mode it was taken in.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TypeVar

from ringlocd.clock import Clock, SystemClock
from ringlocd.drivers.base import Camera
from ringlocd.errors import BadRecording, ConfigError, EndOfStream
from ringlocd.frames import DepthFrame, GrayFrame, Intrinsics
from ringlocd.modes import QualityMode
from ringlocd.recording import Take

log = logging.getLogger(__name__)
_F = TypeVar("_F", GrayFrame, DepthFrame)


@dataclass(frozen=True)
class ReplayParams:
    """Parameters of ``replay://`` URLs."""

    pace: str = field(default="recorded", metadata={"choices": ("recorded", "fast")})
    loop: bool = False


class ReplayCamera(Camera):
    """A recorded take as a camera."""

    scheme = "replay"

    def __init__(
        self, url: str, path: str, params: ReplayParams, clock: Clock | None = None
    ) -> None:
        super().__init__(url)
        if not path.startswith("/"):
            raise ConfigError(
                f"source {url!r}: replay needs an absolute path, as in replay:///abs/path/to/take"
            )
        self.path = path
        self.params = params
        self._clock = clock or SystemClock()
        self._take: Take | None = None
        self._cursor = 0
        self._lap = 0
        self._pace_anchor: tuple[float, int] | None = None  # (clock seconds, stamp ns)

    @property
    def take(self) -> Take:
        """The open take."""
        self._require_online()
        assert self._take is not None
        return self._take

    @property
    def clock(self) -> Clock:
        return self._clock

    @property
    def realtime(self) -> bool:
        return self.params.pace == "recorded"

    def _open(self) -> None:
        self._take = Take(self.path)  # raises BadRecording naming the file
        if self._cursor or self._lap:  # reopened: a new lap, so sequence numbers keep rising
            self._lap += 1
        self._cursor = 0
        self._pace_anchor = None

    def _close(self) -> None:
        self._take = None

    def _intrinsics(self) -> Intrinsics:
        return self.take.intrinsics

    def _position(self) -> int:
        take = self.take
        if self._cursor >= len(take):
            if not self.params.loop:
                raise EndOfStream(f"{self.url}: end of take after {len(take)} frames")
            self._cursor = 0
            self._lap += 1
            self._pace_anchor = None
        return self._cursor

    def _pace(self, stamp_ns: int) -> None:
        """At the recorded pace, wait until this stamp's offset from the first has passed."""
        if self.params.pace != "recorded":
            return
        if self._pace_anchor is None:
            self._pace_anchor = (self._clock.monotonic(), stamp_ns)
            return
        t0, s0 = self._pace_anchor
        self._clock.sleep(t0 + (stamp_ns - s0) / 1e9 - self._clock.monotonic())

    def _relabel(self, seq: int) -> int:
        # A looping take keeps its sequence numbers increasing across laps.
        return seq + self._lap * (self.take.entries[-1].index + 1)

    def _read(self, read: Callable[[int], _F], i: int) -> _F:
        try:
            return read(i)
        except BadRecording:
            self._cursor = i + 1  # skip the broken frame, so the next capture moves on
            raise

    # Pacing comes before reading: a camera's frame exists only once its time has come, so the
    # decoding of the next frame must not overlap the processing of this one.
    def _gray_at(self, i: int) -> GrayFrame:
        self._pace(self.take.entries[i].gray_stamp_ns)
        f = self._read(self.take.gray, i)
        return replace(f, seq=self._relabel(f.seq))  # the exposure is what the take recorded

    def _depth_at(self, i: int) -> DepthFrame:
        self._pace(self.take.entries[i].depth_stamp_ns)
        f = self._read(self.take.depth, i)
        seq = self._relabel(f.seq)
        after = None if f.after is None else replace(f.after, seq=seq)
        return replace(f, seq=seq, after=after)  # the rest (the IR pair too) as recorded

    def _capture_gray(self, mode: QualityMode) -> GrayFrame:
        return self._gray_at(self._position())

    def _capture_depth(self, mode: QualityMode) -> DepthFrame:
        frame = self._depth_at(self._position())
        self._cursor += 1  # a pair ends with its depth
        return frame

    def _capture_after(self, mode: QualityMode) -> GrayFrame | None:
        # A take delivers the after-image it recorded, with the depth frame; there is no third
        # capture to make (base.acquire keeps the one the depth frame carries).
        return None

    def _capture_oneshot(self, mode: QualityMode) -> tuple[GrayFrame, DepthFrame]:
        i = self._position()
        gray, depth = self._gray_at(i), self._depth_at(i)
        self._cursor += 1
        return gray, depth
