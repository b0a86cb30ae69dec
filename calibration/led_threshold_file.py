"""The LED calibration file (kind ``led_threshold``, device ``finger_camera``): the proximity
threshold chosen by :mod:`pbhw.calibration.led_threshold`, the exposure it was measured with,
and its checks on load. What the sensing code reads; the procedure that writes it is apart.

``values``::

    {"schema": "pbhw-led-threshold/1", "threshold": 0.013, "margin": 0.004, "margin_counts": 0.5,
     "gain_counts": 125.0, "blur_px": 3, "near_max_m": 0.01, "far_min_m": 0.02,
     "width_px": 320, "height_px": 240,
     "exposure": {"exposure_s": 0.005, "gain": 1.0, "white_balance_K": 6500.0},
     "score_params": {"motion_tolerance_counts": 3.0}}
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pbhw.calibration.calibration_file import CalibrationFile, load_calibration
from pbhw.errors import CalibrationError
from pbhw.interfaces import ExposureSettings
from pbhw.sensing.proximity import ProximityConfig

KIND = "led_threshold"
DEVICE = "finger_camera"
SCHEMA = "pbhw-led-threshold/1"
FILE_NAME = "finger_camera_led.json"
"""The LED calibration's file name in a calibration folder (the camera's own is ``finger_camera.json``)."""
NEAR_MAX_M = 0.01
"""Surfaces at most this far from the skin [m] are "near" (the LED's reach)."""
FAR_MIN_M = 0.02
"""Surfaces at least this far from the skin [m] are "far"."""
EXTRA_SCORE_PARAMS = ("motion_tolerance_counts",)
"""ProximityConfig fields besides gain and blur that shape the score, recorded where present."""

def led_threshold_path(directory: str | Path) -> Path:
    """Where the LED calibration lives in a calibration folder."""
    return Path(directory) / FILE_NAME


@dataclass(frozen=True)
class LedThreshold:
    """A calibrated proximity threshold.

    Attributes:
        threshold: Score threshold, in units of ``gain_counts``.
        margin: Distance from the threshold to the nearer class tail (module doc), score units.
        gain_counts: The score's normaliser [8-bit counts] the threshold was measured with.
        blur_px: Box filter of the score [px] the threshold was measured with.
        exposure: The camera settings locked during the calibration.
        width_px, height_px: Image size of the camera [px].
        near_max_m, far_min_m: The distances [m] that define near and far.
        score_params: Further score parameters of :class:`~pbhw.sensing.proximity.ProximityConfig`
            the threshold was measured with (:data:`EXTRA_SCORE_PARAMS`, where this pbhw has
            them), by name.
    """

    threshold: float
    margin: float
    gain_counts: float
    blur_px: int
    exposure: ExposureSettings
    width_px: int
    height_px: int
    near_max_m: float = NEAR_MAX_M
    far_min_m: float = FAR_MIN_M
    score_params: dict[str, float] = dataclasses.field(default_factory=dict)

    def values(self) -> dict[str, Any]:
        """The ``values`` object of the calibration file."""
        e = self.exposure
        return {
            "schema": SCHEMA,
            "threshold": self.threshold,
            "margin": self.margin,
            "margin_counts": self.margin * self.gain_counts,
            "gain_counts": self.gain_counts,
            "blur_px": self.blur_px,
            "near_max_m": self.near_max_m,
            "far_min_m": self.far_min_m,
            "width_px": self.width_px,
            "height_px": self.height_px,
            "exposure": {"exposure_s": e.exposure_s, "gain": e.gain, "white_balance_K": e.white_balance_K},
            "score_params": dict(self.score_params),
        }

    def proximity_config(self, base: ProximityConfig | None = None) -> ProximityConfig:
        """``base`` (default: the sim defaults) with this calibration's threshold, gain, blur and
        further score parameters."""
        changes: dict[str, Any] = {
            "threshold": self.threshold,
            "gain_counts": self.gain_counts,
            "blur_px": self.blur_px,
            **self.score_params,
        }
        return dataclasses.replace(base or ProximityConfig(), **changes)


def _num(v: Mapping[str, Any], key: str, where: str, lo: float = -math.inf, hi: float = math.inf) -> float:
    x = v.get(key)
    if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x) or not lo < x < hi:
        raise CalibrationError(f"{where}: {key!r} must be a finite number in ({lo}, {hi}), got {x!r}")
    return float(x)


def led_threshold_from_file(
    calib: CalibrationFile, *, width_px: int | None = None, height_px: int | None = None
) -> LedThreshold:
    """Check and convert an ``led_threshold`` calibration file's values."""
    where = f"{calib.device} LED calibration"
    if calib.kind != KIND:
        raise CalibrationError(f"{where}: a {calib.kind!r} file is not a {KIND!r} calibration")
    v = calib.values
    if v.get("schema") != SCHEMA:
        raise CalibrationError(f"{where}: schema {v.get('schema')!r}, this pbhw reads {SCHEMA!r}")
    w, h = v.get("width_px"), v.get("height_px")
    if not (isinstance(w, int) and isinstance(h, int) and w > 0 and h > 0):
        raise CalibrationError(f"{where}: width_px and height_px must be positive integers")
    if (width_px is not None and w != width_px) or (height_px is not None and h != height_px):
        raise CalibrationError(
            f"{where}: measured at {w}x{h} px but the camera is configured for {width_px}x{height_px} px; "
            "rerun `pbhw calibrate led` at this image size"
        )
    blur = v.get("blur_px")
    if not isinstance(blur, int) or isinstance(blur, bool) or blur < 1:
        raise CalibrationError(f"{where}: blur_px must be an integer >= 1, got {blur!r}")
    e = v.get("exposure")
    if not isinstance(e, dict):
        raise CalibrationError(f"{where}: missing the locked exposure settings ('exposure')")
    exposure = ExposureSettings(
        exposure_s=_num(e, "exposure_s", where, 0.0),
        gain=_num(e, "gain", where, 0.0),
        white_balance_K=_num(e, "white_balance_K", where, 0.0),
        locked=True,
    )
    params = v.get("score_params", {})
    known = {f.name for f in dataclasses.fields(ProximityConfig)}
    if not isinstance(params, dict) or any(k not in known for k in params):
        raise CalibrationError(
            f"{where}: score_params {params!r} name score parameters this pbhw does not have; recalibrate with it"
        )
    score_params = {k: _num(params, k, where) for k in params}
    near, far = _num(v, "near_max_m", where, 0.0, 1.0), _num(v, "far_min_m", where, 0.0, 1.0)
    if not near < far:
        raise CalibrationError(f"{where}: near_max_m {near} must be < far_min_m {far}")
    return LedThreshold(
        threshold=_num(v, "threshold", where, 0.0, 1.0),
        margin=_num(v, "margin", where),
        gain_counts=_num(v, "gain_counts", where, 0.0),
        blur_px=blur,
        exposure=exposure,
        width_px=w,
        height_px=h,
        near_max_m=near,
        far_min_m=far,
        score_params=score_params,
    )


def load_led_threshold(
    path: str | Path,
    *,
    rig: str | None = None,
    width_px: int | None = None,
    height_px: int | None = None,
    max_age_days: float | None = None,
) -> LedThreshold:
    """Load and check the LED calibration file at ``path`` (CalibrationError if it is malformed,
    stale, for another device or rig, or for another image size)."""
    calib = load_calibration(path, kind=KIND, device=DEVICE, rig=rig, max_age_days=max_age_days)
    return led_threshold_from_file(calib, width_px=width_px, height_px=height_px)


# ----------------------------------------------------------------------------- scores
