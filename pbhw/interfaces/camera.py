"""Cameras: an RGB camera (the finger camera) and an RGB-D camera (the fixed Azure Kinect).

A camera produces frames at its own rate. ``latest()`` returns the newest frame without
waiting (``None`` before the first); ``read()`` returns it but raises
:class:`~pbhw.errors.StaleDataError` when it is older than ``max_age_s`` on the rig's clock.
Exposure, gain and white balance can be locked (calibration needs them fixed).
"""

from __future__ import annotations

from abc import abstractmethod
from dataclasses import dataclass

from pbhw.interfaces.device import Device
from pbhw.samples import CameraIntrinsics, ImageSample, RgbdSample


@dataclass(frozen=True, slots=True)
class ExposureSettings:
    """Camera exposure settings; ``locked`` means no automatic adjustment.

    Attributes:
        exposure_s: Exposure time in [s].
        gain: Analogue gain, unitless (1 = none).
        white_balance_K: White-balance colour temperature in [K].
        locked: Whether auto exposure, gain and white balance are off.
    """

    exposure_s: float
    gain: float
    white_balance_K: float
    locked: bool


class RgbCamera(Device):
    """A colour camera."""

    @property
    @abstractmethod
    def intrinsics(self) -> CameraIntrinsics:
        """Intrinsics at the configured image size."""

    @property
    @abstractmethod
    def frame_period_s(self) -> float:
        """Nominal time between frames in [s]."""

    @abstractmethod
    def latest(self) -> ImageSample | None:
        """The newest frame, or None before the first one."""

    @abstractmethod
    def read(self, max_age_s: float | None = None) -> ImageSample:
        """The newest frame; raises StaleDataError if older than ``max_age_s``
        (default: three frame periods)."""

    @abstractmethod
    def exposure(self) -> ExposureSettings:
        """Current exposure settings."""

    @abstractmethod
    def lock_exposure(self, settings: ExposureSettings) -> None:
        """Fix exposure, gain and white balance."""


class RgbdCamera(RgbCamera):
    """A colour camera with registered depth."""

    @abstractmethod
    def latest_rgbd(self) -> RgbdSample | None:
        """The newest colour + depth frame, or None."""

    @abstractmethod
    def read_rgbd(self, max_age_s: float | None = None) -> RgbdSample:
        """The newest colour + depth frame; raises StaleDataError if too old."""
