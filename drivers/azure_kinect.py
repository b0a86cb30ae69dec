"""The fixed RGB-D camera (Azure Kinect) behind :class:`pbhw.interfaces.RgbdCamera`.

Two sources, one frame pipeline: :class:`K4aPlaybackCamera` replays a K4A recording (``.mkv``)
with no SDK (:mod:`pbhw.drivers.k4a_recording` reads the Matroska container: MJPG colour, raw
16-bit depth, the factory calibration); :class:`AzureKinectCamera` drives a device through pyk4a
in a helper process (:mod:`pbhw.drivers.k4a_helper`; pyk4a-bundle needs NumPy 1, so another
interpreter).

``time`` is the device timestamp (centre of exposure) [s]; ``host_time`` the rig's clock on
arrival. ``intrinsics`` is the colour camera from the factory calibration
(:mod:`pbhw.drivers.k4a_calibration`), its rational distortion fitted by the 5-coefficient model
(``fit_error_px``); ``depth_m`` is registered to the colour image
(:class:`~pbhw.drivers.k4a_calibration.DepthRegistration`), along the colour camera's axis [m],
0 where unknown. In full: docs/drivers.md.
"""

from __future__ import annotations

import contextlib
import json
import logging
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from pbhw.clock import Clock
from pbhw.drivers.k4a_calibration import COLOR_MODES, DEPTH_MODES, DepthRegistration, K4aCalibration
from pbhw.drivers.k4a_helper import HELPER_SOURCE, read_helper_message
from pbhw.drivers.k4a_recording import K4aCapture, K4aRecording
from pbhw.drivers.uvc_camera import STALE_AFTER_PERIODS, Grab, StreamingCamera
from pbhw.errors import CalibrationError, DeviceDisconnectedError, DeviceError, InvalidCommandError, StaleDataError
from pbhw.interfaces import ExposureSettings, RgbdCamera, requires_connection
from pbhw.samples import CameraIntrinsics, Health, RgbdSample

log = logging.getLogger(__name__)


# -- the cameras ------------------------------------------------------------------------------
def decode_jpeg_rgb(data: bytes) -> NDArray[np.uint8] | None:
    """An MJPG frame as RGB (H, W, 3), or None when it does not decode."""
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return None if bgr is None else np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)


class _K4aCamera(StreamingCamera, RgbdCamera):
    """What both K4A sources share: the calibration, registration and the RGB-D samples."""

    def __init__(self, name: str, rate_Hz: float, exposure: ExposureSettings, clock: Clock | None) -> None:
        StreamingCamera.__init__(self, name, 1.0 / rate_Hz, exposure, clock)
        self._calib: K4aCalibration | None = None
        self._registration: DepthRegistration | None = None

    @property
    def calibration(self) -> K4aCalibration:
        if self._calib is None:
            raise CalibrationError(f"{self.name}: the factory calibration is read on connect(); connect first")
        return self._calib

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self.calibration.color.intrinsics

    def _set_calibration(self, calib: K4aCalibration) -> None:
        self._calib = calib
        self._registration = DepthRegistration(calib)

    def _frame(
        self, time_s: float, color: bytes | None, depth_mm: NDArray[np.uint16] | None, exposure_s: float | None
    ) -> Grab | None:
        """A capture as a frame; None (dropped) if the colour is missing or corrupt."""
        rgb = None if color is None else decode_jpeg_rgb(color)
        c = self.calibration.color
        if rgb is None or rgb.shape != (c.height_px, c.width_px, 3):
            return None
        depth_m = None
        if depth_mm is not None and self._registration is not None:
            depth_m = self._registration(depth_mm)
        else:
            depth_m = np.zeros((c.height_px, c.width_px), np.float32)
        return Grab(rgb=rgb, time_s=time_s, depth_m=depth_m, exposure_s=exposure_s)

    def wait_rgbd(self, after_seq: int = -1, timeout_s: float = 1.0) -> RgbdSample:
        """Block until an RGB-D frame newer than ``after_seq`` arrived (for tools and tests);
        StaleDataError if none came within ``timeout_s`` [s]."""
        sample = self._wait(after_seq, timeout_s, rgbd=True)
        assert isinstance(sample, RgbdSample)
        return sample

    @requires_connection
    def latest_rgbd(self) -> RgbdSample | None:
        self._check_link()
        return self._latest_rgbd

    @requires_connection
    def read_rgbd(self, max_age_s: float | None = None) -> RgbdSample:
        return self._fresh(self._latest_rgbd, max_age_s)


class K4aPlaybackCamera(_K4aCamera):
    """A K4A recording replayed through the RGB-D camera interface, paced at its recorded
    rate (``speed`` times real time); ``loop`` replays it endlessly with device times going on
    increasing (each pass starts one frame period after the previous pass's last capture).

    Exposure cannot change a recording: ``lock_exposure`` records the settings (``exposure()``
    reports them, with ``locked``) and ``health().detail`` says they are not applied. A
    recording has no exposure time per frame: samples carry ``exposure_s`` of the settings.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        rate_Hz: float | None = None,
        speed: float = 1.0,
        loop: bool = True,
        clock: Clock | None = None,
        name: str = "fixed_camera",
    ) -> None:
        self.recording = K4aRecording(path)
        period = self.recording.tracks["COLOR"].frame_period_s
        settings = ExposureSettings(exposure_s=0.0125, gain=1.0, white_balance_K=4500.0, locked=False)
        super().__init__(name, rate_Hz or (1.0 / period if period > 0 else 5.0), settings, clock)
        if not speed > 0:
            raise InvalidCommandError(f"{name}: speed must be > 0, got {speed}")
        self.speed = speed
        self.loop = loop
        self._iter: Iterator[K4aCapture] | None = None
        self._offset_s = 0.0
        self._last_time_s: float | None = None
        self._t0: tuple[float, float] | None = None  # (device time, host time) of the first frame
        self._ended = False

    def _open(self) -> None:
        if self._ended:
            raise DeviceDisconnectedError(f"{self.name}: end of the recording {self.recording.path}")
        if self._calib is None:
            rec = self.recording
            self._set_calibration(K4aCalibration.from_json(rec.calibration_json, rec.color_resolution, rec.depth_mode))
        self._iter = self.recording.captures()

    def _release(self) -> None:
        self._iter = None

    def _grab(self) -> Grab | None:
        if self._iter is None:
            raise DeviceDisconnectedError(f"{self.name}: the recording is not open")
        cap = next(self._iter, None)
        if cap is None:
            if not self.loop or self._last_time_s is None:
                self._ended = True
                raise DeviceDisconnectedError(f"{self.name}: end of the recording {self.recording.path}")
            first = next(self.recording.captures()).time_s
            self._offset_s = self._last_time_s + self.frame_period_s - first
            self._iter = self.recording.captures()
            cap = next(self._iter)
        t = cap.time_s + self._offset_s
        now = self.clock.now()
        if self._t0 is None:
            self._t0 = (t, now)
        due = self._t0[1] + (t - self._t0[0]) / self.speed
        if due > now:
            self._closing.wait(due - now)
        self._last_time_s = t
        return self._frame(t, cap.color_jpeg, cap.depth_mm, None)

    def _apply_exposure(self, settings: ExposureSettings) -> ExposureSettings:
        return settings

    def health(self) -> Health:
        h = StreamingCamera.health(self)
        if self._exposure.locked:
            return type(h)(
                h.connected, h.ok, h.detail + "; playback: exposure settings recorded, not applied", h.counters
            )
        return h


# -- the device, through pyk4a in a helper interpreter -----------------------------------------
class AzureKinectCamera(_K4aCamera):
    """An Azure Kinect (or an Orbbec Femto through the K4A wrapper) through pyk4a in a helper
    process (see the module docstring).

    Args:
        helper_python: The interpreter that imports pyk4a (a venv with ``pyk4a-bundle`` and
            ``numpy<2``); its absence or a failing import is a DeviceError saying so.
        serial: Device serial number ("" = the only one connected).
        color_resolution: K4A colour mode (``720p``, ...); colour is MJPG.
        depth_mode: K4A depth mode (``NFOV_UNBINNED``, ...).
        rate_Hz: 5, 15 or 30.
        playback: Replay this recording with pyk4a's playback instead of a device (checks the
            helper path against libk4a; also a dry run).
        exposure: Applied on connect when ``locked``.
        open_timeout_s: How long the helper may take to open the device [s].
    """

    def __init__(
        self,
        helper_python: str,
        *,
        serial: str = "",
        color_resolution: str = "720p",
        depth_mode: str = "NFOV_UNBINNED",
        rate_Hz: float = 5.0,
        playback: str = "",
        exposure: ExposureSettings | None = None,
        clock: Clock | None = None,
        name: str = "fixed_camera",
        open_timeout_s: float = 20.0,
    ) -> None:
        if rate_Hz not in (5.0, 15.0, 30.0):
            raise InvalidCommandError(f"{name}: an Azure Kinect runs at 5, 15 or 30 Hz, not {rate_Hz}")
        if color_resolution not in COLOR_MODES or depth_mode not in DEPTH_MODES:
            raise InvalidCommandError(f"{name}: unknown mode {color_resolution!r} / {depth_mode!r}")
        settings = exposure or ExposureSettings(exposure_s=0.0125, gain=128.0, white_balance_K=4500.0, locked=False)
        super().__init__(name, rate_Hz, settings, clock)
        self.helper_python = helper_python
        self.args = {"serial": serial, "color": color_resolution, "depth": depth_mode, "fps": int(rate_Hz),
                     "playback": playback}  # fmt: skip
        self.color_resolution, self.depth_mode = color_resolution, depth_mode
        self._requested = settings
        self.open_timeout_s = open_timeout_s
        self._proc: subprocess.Popen[bytes] | None = None
        self._replies: list[dict[str, Any]] = []
        self._reply = threading.Condition()
        self.serial = serial
        self._ended = False

    def _open(self) -> None:
        if self._ended:
            raise DeviceDisconnectedError(f"{self.name}: end of the played-back recording {self.args['playback']}")
        if not Path(self.helper_python).exists():
            raise DeviceError(
                f"{self.name}: no helper interpreter at {self.helper_python!r}; create one with "
                "`python3.11 -m venv .venv-k4a && .venv-k4a/bin/pip install pyk4a-bundle 'numpy<2'` and set "
                "[bench.fixed_camera] helper_python"
            )
        proc = subprocess.Popen(
            [self.helper_python, "-c", HELPER_SOURCE, json.dumps(self.args)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        )  # fmt: skip
        assert proc.stdout is not None
        timer = threading.Timer(self.open_timeout_s, proc.kill)
        timer.start()
        try:
            header, _ = read_helper_message(proc.stdout)
        except DeviceDisconnectedError:
            err = proc.stderr.read().decode(errors="replace")[-2000:] if proc.stderr else ""
            proc.kill()
            raise DeviceError(
                f"{self.name}: the Kinect helper {self.helper_python} ended while opening: {err}"
            ) from None
        finally:
            timer.cancel()
        if header["type"] == "error":
            proc.kill()
            hint = ""
            if header["what"] == "import":
                hint = f"; {self.helper_python} must have `pip install pyk4a-bundle 'numpy<2'`"
            raise DeviceError(f"{self.name}: the Kinect helper failed to {header['what']}: {header['message']}{hint}")
        self.serial = header.get("serial", self.serial)
        calib = K4aCalibration.from_json(header["calibration_json"], self.color_resolution, self.depth_mode)
        if self._calib is None:
            self._set_calibration(calib)
        self._proc = proc
        if self._requested.locked and not self.args["playback"]:
            self._exposure = self._apply_exposure(self._requested)

    def _release(self) -> None:
        proc, self._proc = self._proc, None
        if proc is None:
            return
        with contextlib.suppress(OSError):
            if proc.stdin is not None:
                proc.stdin.close()
        proc.terminate()
        try:
            proc.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()

    def _grab(self) -> Grab | None:
        proc = self._proc
        if proc is None or proc.stdout is None:
            raise DeviceDisconnectedError(f"{self.name}: the Kinect helper is not running")
        while True:
            header, payloads = read_helper_message(proc.stdout)
            kind = header["type"]
            if kind == "exposure":
                with self._reply:
                    self._replies.append(header)
                    self._reply.notify_all()
                continue
            if kind == "end":
                self._ended = True
                raise DeviceDisconnectedError(f"{self.name}: end of the played-back recording")
            if kind == "error":
                raise DeviceDisconnectedError(f"{self.name}: the Kinect helper failed: {header['message']}")
            color, depth_bytes = payloads
            depth = None
            if header.get("depth_shape"):
                h, w = header["depth_shape"]
                depth = np.frombuffer(depth_bytes, "<u2").reshape(h, w)
            ts_us = header["color_ts_us"] if color else header["depth_ts_us"]
            exposure_us = header.get("exposure_us")
            return self._frame(ts_us * 1e-6, color or None, depth, None if exposure_us is None else exposure_us * 1e-6)

    def _apply_exposure(self, settings: ExposureSettings) -> ExposureSettings:
        proc = self._proc
        if proc is None or proc.stdin is None:
            self._requested = settings
            return settings
        cmd = {"locked": settings.locked, "exposure_us": settings.exposure_s * 1e6, "gain": settings.gain,
               "white_balance_K": settings.white_balance_K}  # fmt: skip
        with self._reply:
            self._replies.clear()
        proc.stdin.write((json.dumps(cmd) + "\n").encode())
        proc.stdin.flush()
        deadline = time.monotonic() + 2.0
        with self._reply:
            if not self._reply.wait_for(lambda: bool(self._replies), max(0.0, deadline - time.monotonic())):
                raise StaleDataError(self.name, 2.0, 2.0)
            reply = self._replies.pop(0)
        if "error" in reply:
            raise DeviceError(f"{self.name}: the Kinect refused the exposure settings: {reply['error']}")
        self._requested = settings
        return ExposureSettings(
            exposure_s=reply["exposure_us"] * 1e-6, gain=float(reply["gain"]),
            white_balance_K=float(reply["white_balance_K"]), locked=not reply["auto"],
        )  # fmt: skip


__all__ = [
    "STALE_AFTER_PERIODS",
    "AzureKinectCamera",
    "K4aPlaybackCamera",
]
