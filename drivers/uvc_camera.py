"""The finger camera on the bench: a UVC camera through OpenCV's V4L2 backend.

:class:`StreamingCamera` is what every real camera driver shares (this one and the Azure
Kinect's): a capture thread that keeps the newest frame, ``latest()`` / ``read(max_age_s)``
with staleness on the rig's clock, a frame counter in which dropped frames leave gaps, and
reconnection after a failing device. :class:`UvcCamera` is the V4L2 source.

Timestamps: ``host_time`` is the rig's clock right after ``grab()`` returned; ``time`` is the
driver's buffer timestamp (V4L2 ``v4l2_buffer.timestamp``, CLOCK_MONOTONIC, which OpenCV gives as
``CAP_PROP_POS_MSEC``) where the backend gives one, else the host time: on Linux both are the
same clock, so ``host_time - time`` is the transfer delay.

Exposure, gain and white balance: :meth:`UvcCamera.lock_exposure` switches the automatics off
(V4L2 ``exposure_auto`` = manual (1), ``white_balance_temperature_auto`` = 0) and sets
``exposure_absolute`` (V4L2 unit 100 µs), ``gain`` and ``white_balance_temperature`` [K], then
reads them back; a control that does not take its value is a DeviceError naming it (the LED
threshold calibration is only valid with all three fixed). :meth:`exposure` reports the values
read back from the device, so they are what a calibration records.

A corrupted or empty frame (a ``retrieve`` that fails, no data, the wrong size) is dropped and
counted (``dropped``), never raised in the capture loop; its slot still advances ``seq``.
"""

from __future__ import annotations

import logging
import math
import threading
from abc import abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import cv2
import numpy as np
from numpy.typing import NDArray

from pbhw.calibration.calibration_file import camera_from_file, load_calibration
from pbhw.clock import Clock, MonotonicClock
from pbhw.errors import (
    CalibrationError,
    DeviceDisconnectedError,
    DeviceError,
    InvalidCommandError,
    StaleDataError,
)
from pbhw.interfaces import ExposureSettings, RgbCamera, requires_connection
from pbhw.samples import CameraIntrinsics, Health, ImageSample, RgbdSample

log = logging.getLogger(__name__)

V4L2_EXPOSURE_MANUAL = 1  # V4L2_CID_EXPOSURE_AUTO values
V4L2_EXPOSURE_APERTURE_PRIORITY = 3
V4L2_EXPOSURE_UNIT_S = 1e-4  # V4L2_CID_EXPOSURE_ABSOLUTE counts 100 µs
STALE_AFTER_PERIODS = 3.0
S = TypeVar("S", ImageSample, RgbdSample)


@dataclass(frozen=True, slots=True)
class Grab:
    """One frame from a source: device time [s] (None: the source has none), colour (H, W, 3)
    RGB uint8, depth [m] in the colour geometry or None, exposure [s], the source's own frame
    number or None."""

    rgb: NDArray[np.uint8]
    time_s: float | None = None
    depth_m: NDArray[np.float32] | None = None
    exposure_s: float | None = None
    device_seq: int | None = None


class StreamingCamera(RgbCamera):
    """A camera fed by a capture thread (see the module docstring).

    Subclasses open the source (:meth:`_open`), block for its next frame (:meth:`_grab`:
    a :class:`Grab`, or None for a corrupted/empty frame that is dropped and counted), release
    it (:meth:`_release`) and apply exposure settings (:meth:`_apply_exposure`).

    Args:
        name: Device name.
        frame_period_s: Nominal frame period [s].
        exposure: Initial exposure settings (what is known before the device reports).
        clock: The rig's clock (host monotonic by default).
        reconnect_interval_s: Wait between attempts to reopen a failed source [s].
    """

    def __init__(
        self,
        name: str,
        frame_period_s: float,
        exposure: ExposureSettings,
        clock: Clock | None = None,
        reconnect_interval_s: float = 0.5,
    ) -> None:
        super().__init__(name)
        self._period_s = frame_period_s
        self._exposure = exposure
        self.clock = clock or MonotonicClock()
        self.reconnect_interval_s = reconnect_interval_s
        self._lock = threading.Lock()
        self._new_frame = threading.Condition(self._lock)
        self._thread: threading.Thread | None = None
        self._running = False
        self._closing = threading.Event()  # wakes the capture thread's reconnect wait
        self._link_error: str | None = None
        self._latest_image: ImageSample | None = None
        self._latest_rgbd: RgbdSample | None = None
        self._seq = -1
        self.counters: dict[str, int] = dict.fromkeys(
            ("frames", "dropped", "source_failures", "reconnects", "stale_reads"), 0
        )

    # -- what a source implements -----------------------------------------------------------
    @abstractmethod
    def _open(self) -> None:
        """Open the source; DeviceError (naming what is missing) if it cannot."""

    @abstractmethod
    def _grab(self) -> Grab | None:
        """Block for the next frame; None for a corrupted/empty one; DeviceError if the source
        failed (it is then reopened)."""

    @abstractmethod
    def _release(self) -> None:
        """Release the source; idempotent."""

    @abstractmethod
    def _apply_exposure(self, settings: ExposureSettings) -> ExposureSettings:
        """Apply ``settings`` and return what the device reports back."""

    # -- lifecycle ---------------------------------------------------------------------------
    @property
    def is_connected(self) -> bool:
        return self._running

    @property
    def frame_period_s(self) -> float:
        return self._period_s

    def connect(self) -> None:
        if self._running:
            return
        self._open()
        self._closing.clear()
        self._running = True
        self._link_error = None
        self._thread = threading.Thread(target=self._loop, name=f"{self.name}-capture", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._running = False
        self._closing.set()
        thread, self._thread = self._thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=2.0)
        self._release()
        with self._lock:
            self._new_frame.notify_all()

    def health(self) -> Health:
        counters = dict(self.counters)
        if not self._running:
            return Health(False, False, "closed", counters)
        if self._link_error is not None:
            return Health(True, False, f"source failed, reopening: {self._link_error}", counters)
        img = self._latest_image
        if img is None:
            return Health(True, True, "waiting for the first frame", counters)
        age_s = self.clock.now() - img.host_time
        if age_s > STALE_AFTER_PERIODS * self._period_s:
            return Health(True, False, f"newest frame is {age_s * 1e3:.0f} ms old", counters)
        return Health(True, True, "streaming", counters)

    # -- the capture thread ------------------------------------------------------------------
    def _loop(self) -> None:
        while self._running:
            try:
                grab = self._grab()
            except DeviceError as exc:
                if not self._running:
                    break
                self.counters["source_failures"] += 1
                self._link_error = str(exc)
                log.warning("%s: %s; reopening", self.name, exc)
                self._reopen()
                continue
            host_time = self.clock.now()
            self._seq += 1
            if grab is None:
                self.counters["dropped"] += 1
                continue
            self._publish(grab, host_time)
        self._running = False

    def _reopen(self) -> None:
        self._release()
        while self._running:
            if self._closing.wait(self.reconnect_interval_s):
                return
            try:
                self._open()
            except DeviceError as exc:
                self._link_error = str(exc)
                continue
            self.counters["reconnects"] += 1
            self._link_error = None
            return

    def _publish(self, grab: Grab, host_time: float) -> None:
        time_s = host_time if grab.time_s is None else grab.time_s
        exposure_s = self._exposure.exposure_s if grab.exposure_s is None else grab.exposure_s
        seq = self._seq if grab.device_seq is None else grab.device_seq
        image = ImageSample(time=time_s, host_time=host_time, seq=seq, rgb=grab.rgb, exposure_s=exposure_s)
        rgbd = None
        if grab.depth_m is not None:
            rgbd = RgbdSample(time_s, host_time, seq, grab.rgb, grab.depth_m, exposure_s)
        with self._lock:
            self._latest_image = image
            if rgbd is not None:
                self._latest_rgbd = rgbd
            self.counters["frames"] += 1
            self._new_frame.notify_all()

    # -- frames ------------------------------------------------------------------------------
    def wait_frame(self, after_seq: int = -1, timeout_s: float = 1.0) -> ImageSample:
        """Block until a frame newer than ``after_seq`` arrived (for tools and tests);
        StaleDataError if none came within ``timeout_s`` [s]."""
        img = self._wait(after_seq, timeout_s, rgbd=False)
        assert isinstance(img, ImageSample)
        return img

    def _wait(self, after_seq: int, timeout_s: float, rgbd: bool) -> ImageSample | RgbdSample:
        def newest() -> ImageSample | RgbdSample | None:
            return self._latest_rgbd if rgbd else self._latest_image

        with self._lock:
            ok = self._new_frame.wait_for(
                lambda: not self._running or ((s := newest()) is not None and s.seq > after_seq), timeout_s
            )
            sample = newest()
        if not ok or sample is None or sample.seq <= after_seq:
            age = math.inf if sample is None else self.clock.now() - sample.host_time
            raise StaleDataError(self.name, age, timeout_s)
        return sample

    def _check_link(self) -> None:
        if self._link_error is not None:
            raise DeviceDisconnectedError(f"{self.name}: {self._link_error}")

    def _fresh(self, sample: S | None, max_age_s: float | None) -> S:
        """``sample`` if the link is up and it is at most ``max_age_s`` old (default three
        frame periods) on the rig's clock; else DeviceDisconnectedError / StaleDataError."""
        self._check_link()
        limit = STALE_AFTER_PERIODS * self._period_s if max_age_s is None else max_age_s
        age = math.inf if sample is None else self.clock.now() - sample.host_time
        if sample is None or age > limit:
            self.counters["stale_reads"] += 1
            raise StaleDataError(self.name, age, limit)
        return sample

    @requires_connection
    def latest(self) -> ImageSample | None:
        self._check_link()
        return self._latest_image

    @requires_connection
    def read(self, max_age_s: float | None = None) -> ImageSample:
        return self._fresh(self._latest_image, max_age_s)

    @requires_connection
    def exposure(self) -> ExposureSettings:
        return self._exposure

    @requires_connection
    def lock_exposure(self, settings: ExposureSettings) -> None:
        for key in ("exposure_s", "gain", "white_balance_K"):
            value = getattr(settings, key)
            if not math.isfinite(value) or value < 0.0:
                raise InvalidCommandError(f"{self.name}: {key} must be finite and >= 0, got {value}")
        if settings.exposure_s > self._period_s:
            raise InvalidCommandError(
                f"{self.name}: exposure {settings.exposure_s * 1e3:.1f} ms is longer than the frame period "
                f"{self._period_s * 1e3:.1f} ms"
            )
        self._exposure = self._apply_exposure(settings)


def camera_intrinsics_file(path: str, device: str, width_px: int, height_px: int) -> CameraIntrinsics:
    """The intrinsics in the ``camera`` calibration file at ``path`` for ``device``, checked for
    the configured image size."""
    calib = load_calibration(path, kind="camera", device=device)
    return camera_from_file(calib, width_px=width_px, height_px=height_px).intrinsics


class UvcCamera(StreamingCamera):
    """A UVC camera on V4L2 (the finger camera), see the module docstring.

    Args:
        device: V4L2 device path (``/dev/video0``; prefer ``/dev/v4l/by-id/...``) or index.
        width_px, height_px: Image size asked of the camera (it must deliver exactly this).
        rate_Hz: Frame rate asked of the camera.
        fourcc: Pixel format (``MJPG`` or ``YUYV``).
        exposure: Settings applied on connect when ``exposure.locked`` (else the automatics run).
        intrinsics: Calibrated intrinsics at this size, or None (``intrinsics`` then raises a
            CalibrationError saying how to calibrate).
        clock: The rig's clock.
        name: Device name.
        api_preference: OpenCV backend (``cv2.CAP_V4L2``; tests replay a file with another).
        capture_factory: Builds the capture object (``cv2.VideoCapture`` by default; tests pass
            a double with its API).
    """

    def __init__(
        self,
        device: str | int,
        width_px: int = 320,
        height_px: int = 240,
        rate_Hz: float = 30.0,
        *,
        fourcc: str = "MJPG",
        exposure: ExposureSettings | None = None,
        intrinsics: CameraIntrinsics | None = None,
        clock: Clock | None = None,
        name: str = "finger_camera",
        api_preference: int = cv2.CAP_V4L2,
        capture_factory: Callable[[str | int, int], Any] | None = None,
    ) -> None:
        settings = exposure or ExposureSettings(exposure_s=0.005, gain=1.0, white_balance_K=4600.0, locked=False)
        super().__init__(name, 1.0 / rate_Hz, settings, clock)
        self.device = device
        self.width_px, self.height_px, self.rate_Hz = width_px, height_px, rate_Hz
        self.fourcc = fourcc
        self._requested = settings
        self._intrinsics = intrinsics
        self._api = api_preference
        self._factory = capture_factory or (lambda dev, api: cv2.VideoCapture(dev, api))
        self._cap: Any = None

    @property
    def intrinsics(self) -> CameraIntrinsics:
        if self._intrinsics is None:
            raise CalibrationError(
                f"{self.name}: no intrinsics for {self.width_px}x{self.height_px}; run `pbhw calibrate intrinsics` "
                "and put the file in the bench config's calibration_dir"
            )
        return self._intrinsics

    def _open(self) -> None:
        cap = self._factory(self.device, self._api)
        if cap is None or not cap.isOpened():
            raise DeviceDisconnectedError(
                f"{self.name}: cannot open camera {self.device!r} (missing device, no permission for the video group, "
                "or in use by another program)"
            )
        cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter.fourcc(*self.fourcc))
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width_px)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height_px)
        cap.set(cv2.CAP_PROP_FPS, self.rate_Hz)
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if (w, h) != (self.width_px, self.height_px):
            cap.release()
            raise DeviceError(
                f"{self.name}: camera {self.device!r} delivers {w}x{h} px, not the configured "
                f"{self.width_px}x{self.height_px}; set [finger_camera] width_px/height_px to a size it supports"
            )
        self._cap = cap
        if self._requested.locked:
            self._exposure = self._apply_exposure(self._requested)

    def _release(self) -> None:
        cap, self._cap = self._cap, None
        if cap is not None:
            cap.release()

    def _grab(self) -> Grab | None:
        cap = self._cap
        if cap is None:
            raise DeviceDisconnectedError(f"{self.name}: camera {self.device!r} is not open")
        if not cap.grab():
            raise DeviceDisconnectedError(f"{self.name}: grab from {self.device!r} failed (unplugged?)")
        stamp_ms = float(cap.get(cv2.CAP_PROP_POS_MSEC))
        ok, bgr = cap.retrieve()
        if not ok or bgr is None or bgr.shape != (self.height_px, self.width_px, 3) or bgr.dtype != np.uint8:
            return None
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        return Grab(rgb=rgb, time_s=stamp_ms * 1e-3 if stamp_ms > 0 else None)

    def _apply_exposure(self, settings: ExposureSettings) -> ExposureSettings:
        cap = self._cap
        if cap is None:
            self._requested = settings
            return settings
        if not settings.locked:
            cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, V4L2_EXPOSURE_APERTURE_PRIORITY)
            cap.set(cv2.CAP_PROP_AUTO_WB, 1)
            self._requested = settings
            return settings
        wanted = {
            cv2.CAP_PROP_AUTO_EXPOSURE: ("exposure_auto", V4L2_EXPOSURE_MANUAL),
            cv2.CAP_PROP_AUTO_WB: ("white_balance_temperature_auto", 0),
            cv2.CAP_PROP_EXPOSURE: ("exposure_absolute", round(settings.exposure_s / V4L2_EXPOSURE_UNIT_S)),
            cv2.CAP_PROP_GAIN: ("gain", settings.gain),
            cv2.CAP_PROP_WB_TEMPERATURE: ("white_balance_temperature", settings.white_balance_K),
        }
        got: dict[int, float] = {}
        for prop, (control, value) in wanted.items():
            cap.set(prop, value)
            got[prop] = float(cap.get(prop))
            if abs(got[prop] - value) > max(1e-6, 0.02 * abs(value)):
                raise DeviceError(
                    f"{self.name}: V4L2 control {control} did not take {value} (reads {got[prop]}); the camera must "
                    "support manual exposure, gain and white balance for the LED calibration (v4l2-ctl -l lists them)"
                )
        self._requested = settings
        return ExposureSettings(
            exposure_s=got[cv2.CAP_PROP_EXPOSURE] * V4L2_EXPOSURE_UNIT_S,
            gain=got[cv2.CAP_PROP_GAIN],
            white_balance_K=got[cv2.CAP_PROP_WB_TEMPERATURE],
            locked=True,
        )
