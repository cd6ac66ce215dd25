"""``sim://``: the simulated speckle structured-light camera behind the camera contract."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from ringlocd.clock import Clock, SystemClock, VirtualClock
from ringlocd.drivers.base import Camera
from ringlocd.drivers.oak import settings as oak_settings
from ringlocd.drivers.sim import stereo
from ringlocd.drivers.sim.params import SimParams
from ringlocd.drivers.sim.render import INTRINSICS, Renderer
from ringlocd.drivers.sim.scene import Scene, build_scene
from ringlocd.drivers.sim.variation import imaging_of
from ringlocd.frames import DepthFrame, GrayFrame, Intrinsics
from ringlocd.modes import QualityMode


class SimCamera(Camera):
    """A deterministic simulated OAK-D Pro looking at rings on a breathing abdomen.

    Each capture takes its mode's time on the injected clock (``gray_s`` for the gray step, the rest
    for the depth step), so a daemon on ``sim://`` keeps the real schedule and tests on a
    :class:`~ringlocd.clock.VirtualClock` run instantly. Frames carry the ground truth at their
    own capture time.
    """

    scheme = "sim"

    def __init__(self, url: str, params: SimParams, clock: Clock | None = None) -> None:
        super().__init__(url)
        self.params = params
        if params.clock == "virtual":
            clock = clock if isinstance(clock, VirtualClock) else VirtualClock()
        self._clock = clock or SystemClock()
        self._scene: Scene | None = None
        self._renderer: Renderer | None = None
        self._seq = 0
        self._t_open = 0.0

    @property
    def realtime(self) -> bool:
        return not isinstance(self._clock, VirtualClock)

    @property
    def clock(self) -> Clock:
        return self._clock

    def _open(self) -> None:
        if self._renderer is None:  # the scene is fixed for a seed: build it once per camera
            self._scene = build_scene(self.params)
            p = self.params
            self._renderer = Renderer(
                self._scene, INTRINSICS, imaging_of(p), distance_mm=p.distance_mm, seed=p.seed
            )
        self._t_open = self._clock.monotonic()

    def _close(self) -> None:
        pass  # nothing to release; the scene is kept so a reopened camera shows the same world

    def _intrinsics(self) -> Intrinsics:
        # The simulator's depth is registered exactly, unless misalign_px shifts it by that much
        # in a random direction; the sigma along any one direction is then misalign_px / sqrt 2.
        # Like a calibrated device, the source states its own registration, unless told to state
        # another (stated_registration_px: an uncalibrated device states the default 0.3).
        stated = self.params.stated_registration_px
        truth = self.params.misalign_px / math.sqrt(2.0)
        # Its depth model has no matcher's bias (INTRINSICS); its matcher has the one measured.
        bias = stereo.MATCHED_BIAS_PX if self.params.stereo == "matched" else 0.0
        return replace(
            INTRINSICS, registration_px=stated if stated >= 0 else truth, matching_bias_px=bias
        )

    @property
    def scene(self) -> Scene:
        """The scene being rendered (for tests and the bench)."""
        self._require_online()
        assert self._scene is not None
        return self._scene

    # --- captures --------------------------------------------------------------------------------
    def _breathing_mm(self, t: float) -> float:
        p = self.params
        return p.breathing_mm * math.sin(2 * math.pi * p.breathing_hz * (t - self._t_open))

    def _expose(self, step_s: float) -> tuple[float, int, int]:
        """Wait out one acquisition step; return the breathing offset, the stamp and device time."""
        start = self._clock.monotonic()
        offset = self._breathing_mm(start + step_s / 2)  # the body as seen mid-step
        self._clock.sleep(start + step_s - self._clock.monotonic())
        device_ns = round((self._clock.monotonic() - self._t_open) * 1e9)
        return offset, self._clock.now_ns(), device_ns

    def _next_seq(self) -> int:
        self._seq += 1
        return self._seq

    def _rng(self, seq: int, stream: int) -> np.random.Generator:
        return np.random.default_rng([self.params.seed, seq, stream])

    def _render(self, offset: float) -> tuple[Renderer, Scene, np.ndarray]:
        assert self._renderer is not None and self._scene is not None
        # Moving the body by +offset along its normal is moving the camera by -offset.
        return self._renderer, self._scene, -offset * self._scene.body_normal

    def _gray(self, mode: QualityMode, step_s: float, moved_mm: float = 0.0) -> GrayFrame:
        offset, stamp, dev = self._expose(step_s)
        offset += moved_mm
        renderer, scene, origin = self._render(offset)
        seq = self._next_seq()
        sensor, exposure = self._sensor(mode)
        image = renderer.gray(
            renderer.hits(origin), origin, mode, self.params.lux, self._rng(seq, 1), sensor
        )
        return GrayFrame(image, seq, stamp, mode.name, dev, scene.truth(offset), exposure)

    def _sensor(self, mode: QualityMode) -> tuple[tuple[int, int], float]:
        """The (exposure us, ISO) the OAK driver would set for the asked exposure, and what
        that is as a multiple of the mode's (GrayFrame.exposure)."""
        sensor = oak_settings.exposure_for(mode, self._exposure)
        return sensor, oak_settings.exposure_scale(mode, *sensor)

    def _depth(self, mode: QualityMode, step_s: float) -> DepthFrame:
        offset, stamp, dev = self._expose(step_s)
        # motion_mm: the body moved this far along its normal since the gray step (a breath
        # caught between the two steps); oneshot has one exposure, so none.
        offset += self.params.motion_mm
        renderer, scene, origin = self._render(offset)
        seq = self._next_seq()
        sensor, _ = self._sensor(mode)
        depth, pair = renderer.depth_and_pair(
            renderer.hits(origin), origin, mode, self._rng(seq, 2), self.params.lux, sensor
        )
        return DepthFrame(depth, seq, stamp, mode.name, dev, scene.truth(offset), pair=pair)

    def _capture_gray(self, mode: QualityMode) -> GrayFrame:
        return self._gray(mode, mode.gray_s)

    def _capture_depth(self, mode: QualityMode) -> DepthFrame:
        return self._depth(mode, mode.depth_s)

    def _capture_after(self, mode: QualityMode) -> GrayFrame:
        # motion_mm is a move caught between the gray and the depth step; the body stays there.
        return self._gray(mode, mode.gray_s, self.params.motion_mm)

    def _capture_oneshot(self, mode: QualityMode) -> tuple[GrayFrame, DepthFrame]:
        return self._oneshot(mode)

    def _oneshot(self, mode: QualityMode) -> tuple[GrayFrame, DepthFrame]:
        offset, stamp, dev = self._expose(mode.acquisition_s)
        renderer, scene, origin = self._render(offset)
        hits = renderer.hits(origin)
        seq = self._next_seq()
        sensor, exposure = self._sensor(mode)
        image = renderer.gray(hits, origin, mode, self.params.lux, self._rng(seq, 1), sensor)
        depth, pair = renderer.depth_and_pair(
            hits, origin, mode, self._rng(seq, 2), self.params.lux, sensor
        )
        truth = scene.truth(offset)
        return (
            GrayFrame(image, seq, stamp, mode.name, dev, truth, exposure),
            DepthFrame(depth, seq, stamp, mode.name, dev, truth, pair=pair),
        )
