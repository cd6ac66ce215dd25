"""The quality-mode table: the one place that says what each acquisition mode does.

The seed paper (section 4) names five camera modes, from high to low quality: static quality,
static balance, static fast, dynamic balance and dynamic fast, with acquisition times of 2.1 s,
1.7 s and 0.5 s for the first, second and last. ``oneshot`` is the simultaneous acquisition of
section 2: gray and depth from one exposure with the dot projector on, so the gray image carries
the speckle ("snowflake") pattern.

Why the two times the paper does not give: acquisition time is dominated by the depth frames a mode
averages (each costs about a stereo frame plus the temporal filter's settling), and the gray step
costs a fixed illumination switch (flood on, projector off, in-flight frames discarded). With 8, 6,
4, 2 and 1 averaged depth frames the two known end points put static fast at 1.2 s and dynamic
balance at 0.8 s, which keeps the steps between neighbours roughly even (0.4, 0.5, 0.4, 0.3 s).

On the OAK-D Pro every illumination switch (flood on for gray, projector on for depth) costs about
two stereo frame periods (~67 ms at 30 fps): frames already in flight were exposed under the old
light and are discarded by timestamp (drivers/oak/camera.py). The gray_s budgets include it.

Brightness: the table shortens the gray exposure where motion would blur it (8000 us static, down to
2000 us dynamic_fast). Light collected falls with it, and a sensor at a fixed gain would show the
ring four times darker in dynamic_fast; so each mode's sensor gain (``gray_gain``, relative to
REFERENCE_ISO) makes up the difference, and every mode's gray image is as bright as one exposed
REFERENCE_EXPOSURE_US at REFERENCE_ISO. The cost is noise: the same image from fewer electrons.

Resolution: every mode delivers gray and depth on the same 1280x800 pixel grid (the contract).
``depth_resolution`` is the grid stereo matching runs on. 800P needs extended disparity at 400 mm
(without it the minimum depth is about 700 mm); 400P halves the focal length in pixels and so
doubles the depth noise, and its depth is upsampled to the gray grid.

Sub-pixel disparity: the matcher resolves disparity to 1/2^``subpixel_bits`` of a pixel of its
grid, so depth takes only the values f B 2^bits / n for whole n (``disparity_grid``), in steps of
z^2 / (f B 2^bits): 0.30 mm at 400 mm on the 800P grid with 3 bits, 1.4 mm at 600 mm on 400P.
With extended disparity, disparities of EXTENDED_FROM_PX and more are matched on images of half
the size (depthai: "combined from full resolution and downscaled images"), so there the steps
may be twice as coarse (every other n); whether the firmware's sub-pixel pass restores them is
not documented, so the coarse case is the one stated until a device shows otherwise (ringlocd
check's depth grid line counts the odd n). The noise of the matching dithers those steps away
where it is over about a third of one; a face seen straight on with less becomes a staircase,
and each pose states what that leaves in it (pipeline/uncertainty.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType

from ringlocd.errors import ConfigError

# The stereo engine's own search covers disparities of 0-95 px; extended disparity adds 96-190.
EXTENDED_FROM_PX = 96
SEARCH_PX = (95, 190)  # the largest disparity matched, without and with extended disparity

REFERENCE_EXPOSURE_US = 8000  # the gray exposure that needs no extra gain (static modes)
REFERENCE_ISO = 400  # the sensor gain at that exposure


@dataclass(frozen=True)
class QualityMode:
    """One row of the mode table. Times are seconds, exposures microseconds, intensities 0..1."""

    name: str
    gray_exposure_us: int
    flood: float
    projector: float
    depth_frames: int
    depth_resolution: str  # "800P" or "400P": the stereo matching grid
    extended_disparity: bool
    stereo_preset: str  # depthai v3 dai.node.StereoDepth.PresetMode name
    acquisition_s: float  # expected total: gray step plus depth step (or one oneshot capture)
    gray_s: float  # the gray step's share of acquisition_s (0 for oneshot: one exposure)
    oneshot: bool = False

    @property
    def gray_gain(self) -> float:
        """The sensor gain, relative to REFERENCE_ISO, that makes this mode's gray exposure as
        bright as the reference one (module docstring, "Brightness")."""
        return REFERENCE_EXPOSURE_US / self.gray_exposure_us

    @property
    def depth_s(self) -> float:
        """The depth step's share of the acquisition time."""
        return self.acquisition_s - self.gray_s

    @property
    def cycle_s(self) -> float:
        """One whole acquisition: a two-step mode adds a second gray step after the depth step
        (DepthFrame.after, which brackets it so motion shows); oneshot is its one exposure."""
        return self.acquisition_s if self.oneshot else self.acquisition_s + self.gray_s

    @property
    def depth_scale_px(self) -> int:
        """How many output pixels one stereo-matching pixel spans along each axis."""
        return 2 if self.depth_resolution == "400P" else 1

    @property
    def subpixel_bits(self) -> int:
        """The stereo matcher's fractional disparity bits: 5 in the static modes, 3 in the
        others (the device's median filter, which their unaveraged frames need, works only
        with 3)."""
        return 5 if self.name.startswith("static") else 3

    def disparity_grid(self, fx: float, baseline_mm: float) -> DisparityGrid:
        """Which depths one frame of this mode can hold. ``fx`` is the output grid's focal
        length (px; the matching grid's is fx / depth_scale_px), ``baseline_mm`` the stereo
        baseline the device divides by (0 where not known: then nothing is known)."""
        f_b = fx / self.depth_scale_px * baseline_mm
        coarse = f_b / EXTENDED_FROM_PX if self.extended_disparity else 0.0
        nearest = f_b / SEARCH_PX[self.extended_disparity]
        return DisparityGrid(f_b * 2.0**self.subpixel_bits, coarse, f_b, nearest)


@dataclass(frozen=True)
class DisparityGrid:
    """One frame's depth from the matcher is ``scale_mm`` / n for a whole number n of sub-pixel
    disparity steps (scale_mm = f B 2^bits; 0: not known). Nearer than ``coarse_within_mm`` the
    disparity comes from extended disparity's half-size images, and only every other n may
    occur (module docstring)."""

    scale_mm: float
    coarse_within_mm: float = 0.0
    focal_baseline_mm: float = 0.0  # f B of the matching grid (px mm; 0: not known)
    # Nearer than this the disparity is beyond the search (SEARCH_PX) and nothing is matched:
    # 347 mm on the OAK-D Pro's 800P grid with extended disparity, 174 mm on 400P (0: not known).
    nearest_mm: float = 0.0

    def scale_at(self, z_mm: float) -> float:
        """The grid's constant for depths near ``z_mm``: its steps are z^2 / this, twice as
        coarse where extended disparity may have matched them at half size."""
        return self.scale_mm / 2.0 if z_mm < self.coarse_within_mm else self.scale_mm

    def depth_per_px(self, z_mm: float) -> float:
        """How far one pixel of the matching grid's disparity moves a depth near ``z_mm`` (mm;
        0 where not known): z^2 / (f B). Not doubled where extended disparity may match on
        half-size images (scale_at): a matcher's bias is measured in the pixels it reports."""
        if self.focal_baseline_mm <= 0:
            return 0.0
        return z_mm * z_mm / self.focal_baseline_mm


_TABLE = (
    QualityMode("static_quality", 8000, 1.0, 1.0, 8, "800P", True, "HIGH_DETAIL", 2.1, 0.3),
    QualityMode("static_balance", 8000, 1.0, 1.0, 6, "800P", True, "HIGH_DETAIL", 1.7, 0.3),
    QualityMode("static_fast", 6000, 1.0, 1.0, 4, "800P", True, "DEFAULT", 1.2, 0.25),
    QualityMode("dynamic_balance", 3000, 1.0, 0.8, 2, "800P", True, "ACCURACY", 0.8, 0.2),
    QualityMode("dynamic_fast", 2000, 1.0, 0.8, 1, "400P", True, "DENSITY", 0.5, 0.15),
    QualityMode("oneshot", 3000, 0.3, 1.0, 1, "800P", True, "ACCURACY", 0.25, 0.0, True),
)

MODES: MappingProxyType[str, QualityMode] = MappingProxyType({m.name: m for m in _TABLE})
DEFAULT_MODE = "static_balance"


def get_mode(mode: str | QualityMode) -> QualityMode:
    """Return the table row for ``mode`` (a name or a row); unknown names raise ConfigError."""
    if isinstance(mode, QualityMode):
        return mode
    try:
        return MODES[mode]
    except KeyError:
        raise ConfigError(
            f"unknown quality mode {mode!r}; expected one of {', '.join(MODES)}"
        ) from None
