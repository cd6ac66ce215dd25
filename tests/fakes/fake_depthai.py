"""A fake at the depthai boundary that behaves like the real device's queues.

Frames come from a stereo sensor running at ``settings.fps``: frame k is exposed at t0 + k/fps
under the illumination in force when its exposure *started*, so frames already in flight when
the emitters change carry the old light, as on the device. Output queues hold the last four
frames (non-blocking, like ``createOutputQueue(maxSize=4, blocking=False)``); a slow reader
loses the oldest. Gray pixel (0, 0) is 255 when the projector lit the exposure and (0, 1) is the
flood level in percent, so tests can see which light a frame had. Depth is mostly invalid without
the projector, as stereo on a textureless scene is. ``unplug()`` makes every call fail the way a
lost device does (DeviceLost); ``plug()`` brings it back.
"""

from __future__ import annotations

import threading
import time

import numpy as np
from ringlocd.drivers.oak.backend import DeviceLost, DeviceRecord, RawFrame, StreamSettings

QUEUE_SIZE = 4


class FakeLink:
    def __init__(self, backend: FakeBackend, settings: StreamSettings, generation: int) -> None:
        self.settings = settings
        self._backend = backend
        self._gen = generation  # an unplug bumps the backend's generation: this link is dead
        self._t0 = time.monotonic()
        self._light: list[tuple[float, float, float]] = [(self._t0 - 1.0, 0.0, 0.0)]
        self._cursor = {"gray": 0, "depth": 0}
        self._rng = np.random.default_rng(0)
        self.closed = False
        self.illumination_calls: list[tuple[float, float]] = []

    def _alive(self) -> None:
        if self.closed or not self._backend.present or self._backend.generation != self._gen:
            raise DeviceLost("Couldn't read data from stream (X_LINK_ERROR)")

    def intrinsics(self) -> tuple[float, float, float, float]:
        self._alive()
        return (880.0, 880.0, 639.5, 399.5)

    def set_illumination(self, projector: float, flood: float) -> None:
        self._alive()
        self.illumination_calls.append((projector, flood))
        self._light.append((time.monotonic(), projector, flood))

    def _light_at(self, t: float) -> tuple[float, float]:
        p = f = 0.0
        for since, proj, fl in self._light:
            if since <= t:
                p, f = proj, fl
        return p, f

    def _next(self, stream: str, timeout_s: float) -> RawFrame | None:
        self._alive()
        period = 1.0 / self.settings.fps
        now = time.monotonic()
        newest = int((now - self._t0) / period)
        k = max(self._cursor[stream], newest - QUEUE_SIZE + 1)  # older frames fell out
        t_k = self._t0 + k * period
        if t_k > now + timeout_s:
            time.sleep(timeout_s)
            return None
        if t_k > now:
            time.sleep(t_k - now)
        self._alive()
        self._cursor[stream] = k + 1
        projector, flood = self._light_at(t_k)
        return RawFrame(self._image(stream, projector, flood), k, t_k, t_k - self._t0 + 100.0)

    def _image(self, stream: str, projector: float, flood: float) -> np.ndarray:
        s = self.settings
        if stream == "gray":
            img = self._rng.integers(20, 60, (s.height, s.width), dtype=np.uint8)
            img += np.uint8(round(120 * flood))
            img[0, 0] = 255 if projector > 0 else 0
            img[0, 1] = round(100 * flood)
            return img
        h, w = s.stereo_height, s.stereo_width
        depth = (400 + self._rng.normal(0, 0.5, (h, w))).round().astype(np.uint16)
        depth[: h // 20] = 0  # a black matte strip: never matched
        if projector <= 0:
            depth[self._rng.random((h, w)) < 0.9] = 0  # no texture: most pixels unmatched
        return depth

    def next_gray(self, timeout_s: float) -> RawFrame | None:
        return self._next("gray", timeout_s)

    def next_depth(self, timeout_s: float) -> RawFrame | None:
        return self._next("depth", timeout_s)

    def usb_speed(self) -> str:
        return self._backend.speed

    def close(self) -> None:
        self.closed = True


class FakeBackend:
    """Discovery and connection of one fake OAK-D Pro."""

    def __init__(
        self, present: bool = True, appear_after_s: float | None = None, speed: str = "super"
    ) -> None:
        self.present = present
        self.speed = speed
        self.generation = 0
        self.connects = 0
        self.links: list[FakeLink] = []
        if appear_after_s is not None:
            self.present = False
            threading.Timer(appear_after_s, self.plug).start()

    def unplug(self) -> None:
        self.present = False
        self.generation += 1

    def plug(self) -> None:
        self.present = True

    def list_devices(self) -> list[DeviceRecord]:
        return [DeviceRecord("1.3", "14442C10D13EABCE00", "unbooted")] if self.present else []

    def connect(self, device: DeviceRecord, settings: StreamSettings) -> FakeLink:
        if not self.present:
            raise RuntimeError("Cannot find any device with given deviceInfo")
        self.connects += 1
        link = FakeLink(self, settings, self.generation)
        self.links.append(link)
        return link
