"""Calibration of the sensor board's reward sensors: raw 12-bit ADC counts to physical readings.

A calibration file of kind ``"reward_sensors"`` (format: :mod:`pbhw.calibration.calibration_file`)
holds, in ``values``::

    {
      "schema": "pbhw-reward-sensors/1",
      "adc_counts_full_scale": 4096,          # counts per ADC reference (16 x 10 bit / 4)
      "adc_vref_V": 5.0,
      "cap":  {"poly_rad_of_counts": [c0, c1, ...], "counts_range": [lo, hi]},
      "dial": {"poly_rad_of_counts": [c0, c1, ...], "counts_range": [lo, hi]},
      "breaker": {"on_threshold_V": 3.0, "off_threshold_V": 2.0, "debounce_samples": 3}
    }

``poly_rad_of_counts`` are the coefficients, lowest power first, of the angle in [rad] as a
polynomial of the raw counts; ``counts_range`` is the range the fit was made over (a reading
outside it is still converted, and counted by the driver as out of range). The breaker volts
are ``counts * adc_vref_V / adc_counts_full_scale``, the datasheet's transfer (ADC = Vin * 1024 /
Vref per conversion, so 4096 counts per Vref; the largest reading is 4092, 4.995 V); its state
comes from a Schmitt trigger (on above ``on_threshold_V``, off below ``off_threshold_V``) with a debounce of
``debounce_samples`` consecutive samples, the same rule the firmware applies to its own flag.

:func:`default_sim_calibration` is the calibration of the sim rig's sensor models (below), which
``pbhw.sim.board_wire_mock`` turns joint angles into volts with: a flex sensor in a divider on
the ketchup-bottle cap, a linear potentiometer on the dial, and a 0 / 4.5 V breaker output.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.polynomial import Polynomial

from pbhw.calibration.calibration_file import CalibrationFile, load_calibration
from pbhw.drivers import board_protocol as _bp
from pbhw.errors import CalibrationError

SCHEMA = "pbhw-reward-sensors/1"
KIND = "reward_sensors"
ADC_COUNTS_FULL_SCALE = 4096
"""12-bit counts per reference voltage: the datasheet's ADC = Vin * 1024 / Vref, 16 conversions
summed, ``(sum + 2) >> 2`` (``firmware/src/config.h``, ADC_COUNTS_PER_VREF). The largest reading
is :data:`ADC_COUNTS_MAX`."""
ADC_COUNTS_MAX = _bp.ADC_COUNTS_MAX
"""Largest reading, ``(16 * 1023 + 2) >> 2`` (Vin at or above 1022.5 / 1024 of Vref)."""
ADC_VREF_V = 5.0

# ---------------------------------------------------------------- sim rig's sensor models

FLEX_R_FLAT_OHM = 25_000.0
"""Flex-sensor resistance when straight (lid closed) [Ω]."""
FLEX_R_PER_RAD_OHM = 25_000.0
"""Increase of the flex-sensor resistance per radian of bend [Ω/rad] (about 25 → 90 kΩ open)."""
FLEX_DIVIDER_R_OHM = 47_000.0
"""Fixed divider resistor from A0 to ground; the flex sensor goes from Vcc to A0 [Ω]."""
CAP_RANGE_RAD = (0.0, 2.618)
"""Range of the cap hinge (sim/assets/objects/ketchup_bottle.xml) [rad]."""

POT_TRAVEL_RAD = 5.236
"""Electrical travel of the dial's linear potentiometer (300°) [rad]."""
POT_ZERO_FRACTION = 0.05
"""Wiper position, as a fraction of the travel, at dial angle 0."""
DIAL_RANGE_RAD = (0.0, 4.712)
"""Range of the dial joint (sim/assets/objects/dial.xml) [rad]."""

BREAKER_ON_V = 4.5
"""Breaker output while on [V] (5 V through the contacts and a series diode); 0 V while off."""


def flex_volts(angle_rad: float, vcc_V: float = ADC_VREF_V) -> float:
    """Divider output [V] of the cap's flex sensor bent by ``angle_rad`` (0 = lid closed)."""
    r_flex = FLEX_R_FLAT_OHM + FLEX_R_PER_RAD_OHM * max(0.0, angle_rad)
    return vcc_V * FLEX_DIVIDER_R_OHM / (FLEX_DIVIDER_R_OHM + r_flex)


def pot_volts(angle_rad: float, vcc_V: float = ADC_VREF_V) -> float:
    """Wiper voltage [V] of the dial's potentiometer at ``angle_rad``, clamped to the track."""
    fraction = min(1.0, max(0.0, POT_ZERO_FRACTION + angle_rad / POT_TRAVEL_RAD))
    return vcc_V * fraction


def volts_to_counts(volts: float) -> float:
    """Ideal 12-bit reading [counts] of ``volts`` (not rounded, not clipped to :data:`ADC_COUNTS_MAX`)."""
    return volts * ADC_COUNTS_FULL_SCALE / ADC_VREF_V


# ---------------------------------------------------------------- calibration


@dataclass(frozen=True)
class SensorPolynomial:
    """Angle [rad] as a polynomial of raw counts.

    Attributes:
        coeffs: Coefficients, lowest power first.
        counts_range: (lo, hi) counts the fit covers.
    """

    coeffs: tuple[float, ...]
    counts_range: tuple[float, float]

    def __call__(self, counts: float) -> float:
        """The angle [rad] at ``counts``."""
        acc = 0.0
        for c in reversed(self.coeffs):  # Horner
            acc = acc * counts + c
        return acc

    def in_range(self, counts: float) -> bool:
        lo, hi = self.counts_range
        return lo <= counts <= hi

    def to_json(self) -> dict[str, Any]:
        return {"poly_rad_of_counts": list(self.coeffs), "counts_range": list(self.counts_range)}


@dataclass(frozen=True)
class BreakerCalibration:
    """Breaker volts → state.

    Attributes:
        on_threshold_V: The state may switch on only above this [V].
        off_threshold_V: The state may switch off only below this [V].
        debounce_samples: Consecutive samples beyond a threshold before the state follows.
    """

    on_threshold_V: float = 3.0
    off_threshold_V: float = 2.0
    debounce_samples: int = 3

    def to_json(self) -> dict[str, Any]:
        return {
            "on_threshold_V": self.on_threshold_V,
            "off_threshold_V": self.off_threshold_V,
            "debounce_samples": self.debounce_samples,
        }


@dataclass(frozen=True)
class RewardCalibration:
    """The reward-sensor calibration of one board.

    Attributes:
        cap, dial: Angle polynomials of the flex sensor (A0) and the potentiometer (A1).
        breaker: Breaker thresholds and debounce (A2).
        adc_counts_full_scale: Counts at the reference voltage.
        adc_vref_V: ADC reference [V].
        created_utc, rig, method: Stamp of the file it came from (for logs).
    """

    cap: SensorPolynomial
    dial: SensorPolynomial
    breaker: BreakerCalibration = BreakerCalibration()
    adc_counts_full_scale: int = ADC_COUNTS_FULL_SCALE
    adc_vref_V: float = ADC_VREF_V
    created_utc: str = ""
    rig: str = ""
    method: str = ""

    def volts(self, counts: float) -> float:
        """Input voltage [V] of a raw reading."""
        return counts * self.adc_vref_V / self.adc_counts_full_scale

    def values(self) -> dict[str, Any]:
        """The ``values`` object of the calibration file."""
        return {
            "schema": SCHEMA,
            "adc_counts_full_scale": self.adc_counts_full_scale,
            "adc_vref_V": self.adc_vref_V,
            "cap": self.cap.to_json(),
            "dial": self.dial.to_json(),
            "breaker": self.breaker.to_json(),
        }

    def to_file(self, device: str, rig: str, method: str, quality: dict[str, Any] | None = None) -> CalibrationFile:
        """A calibration file of this calibration for ``device`` on ``rig``."""
        return CalibrationFile(
            kind=KIND, device=device, rig=rig, values=self.values(), method=method, quality=quality or {}
        )


def _number(v: dict[str, Any], key: str, where: str) -> float:
    x = v.get(key)
    if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
        raise CalibrationError(f"{where}: {key!r} must be a finite number, got {x!r}")
    return float(x)


def monotonic_sign(poly: Any, counts_range: tuple[float, float], n: int = 512) -> int:
    """+1 if ``poly`` (angle of counts) strictly rises over ``counts_range``, -1 if it strictly
    falls, 0 if it is not monotonic there (its derivative checked at ``n`` points)."""
    lo, hi = counts_range
    x = np.linspace(lo, hi, n)
    slope = np.polyval(np.polyder(np.asarray(poly.coef if hasattr(poly, "coef") else poly, dtype=float)[::-1]), x)
    if np.all(slope > 0.0):
        return 1
    if np.all(slope < 0.0):
        return -1
    return 0


def _poly(v: Any, where: str) -> SensorPolynomial:
    if not isinstance(v, dict):
        raise CalibrationError(f"{where}: must be an object with poly_rad_of_counts and counts_range")
    coeffs = v.get("poly_rad_of_counts")
    rng = v.get("counts_range")
    if not isinstance(coeffs, list) or not 1 <= len(coeffs) <= 8:
        raise CalibrationError(f"{where}: poly_rad_of_counts must be a list of 1..8 numbers")
    if not isinstance(rng, list) or len(rng) != 2:
        raise CalibrationError(f"{where}: counts_range must be [lo, hi]")
    c = [_number({"c": x}, "c", f"{where}.poly_rad_of_counts") for x in coeffs]
    lo, hi = (_number({"c": x}, "c", f"{where}.counts_range") for x in rng)
    if not 0 <= lo < hi <= 4095:
        raise CalibrationError(f"{where}: counts_range [{lo}, {hi}] must satisfy 0 <= lo < hi <= 4095")
    if len(c) > 1 and monotonic_sign(c, (lo, hi)) == 0:
        raise CalibrationError(
            f"{where}: poly_rad_of_counts is not monotonic over counts_range [{lo}, {hi}] (one reading would map "
            "to two angles); recalibrate (pbhw calibrate reward)"
        )
    return SensorPolynomial(tuple(c), (lo, hi))


def calibration_from_file(calib: CalibrationFile) -> RewardCalibration:
    """Check and convert the ``values`` of a ``reward_sensors`` calibration file."""
    where = f"{calib.device} reward-sensor calibration"
    if calib.kind != KIND:
        raise CalibrationError(f"{where}: a {calib.kind!r} file is not a {KIND!r} calibration")
    v = calib.values
    if v.get("schema") != SCHEMA:
        raise CalibrationError(f"{where}: schema {v.get('schema')!r}, this pbhw reads {SCHEMA!r}")
    full = _number(v, "adc_counts_full_scale", where)
    vref = _number(v, "adc_vref_V", where)
    if not (full > 0 and vref > 0):
        raise CalibrationError(f"{where}: adc_counts_full_scale and adc_vref_V must be > 0")
    b = v.get("breaker")
    if not isinstance(b, dict):
        raise CalibrationError(f"{where}: missing breaker object")
    on = _number(b, "on_threshold_V", f"{where}.breaker")
    off = _number(b, "off_threshold_V", f"{where}.breaker")
    n = b.get("debounce_samples")
    if not off < on or not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise CalibrationError(f"{where}: breaker needs off_threshold_V < on_threshold_V and debounce_samples >= 1")
    return RewardCalibration(
        cap=_poly(v.get("cap"), f"{where}.cap"),
        dial=_poly(v.get("dial"), f"{where}.dial"),
        breaker=BreakerCalibration(on, off, n),
        adc_counts_full_scale=int(full),
        adc_vref_V=vref,
        created_utc=calib.created_utc,
        rig=calib.rig,
        method=calib.method,
    )


def load_reward_calibration(
    path: str | Path, device: str = "board", rig: str | None = None, max_age_days: float | None = None
) -> RewardCalibration:
    """Load and check the reward-sensor calibration file at ``path`` for ``device``."""
    return calibration_from_file(load_calibration(path, kind=KIND, device=device, rig=rig, max_age_days=max_age_days))


def _fit(model: Any, angle_range: tuple[float, float], degree: int) -> tuple[SensorPolynomial, float]:
    angles = np.linspace(angle_range[0], angle_range[1], 400)
    counts = np.array([volts_to_counts(model(a)) for a in angles])
    poly = Polynomial.fit(counts, angles, degree).convert()
    err = float(np.max(np.abs(poly(counts) - angles)))
    lo, hi = float(counts.min()), float(counts.max())
    return SensorPolynomial(tuple(float(c) for c in poly.coef), (math.floor(lo), math.ceil(hi))), err


def default_sim_calibration() -> RewardCalibration:
    """The calibration of the sim rig's sensor models (fits of their inverses: the flex divider
    with a degree-5 polynomial, max fit error below 1 mrad; the potentiometer exactly linear)."""
    cap, _ = _fit(flex_volts, CAP_RANGE_RAD, 5)
    dial, _ = _fit(pot_volts, DIAL_RANGE_RAD, 1)
    return RewardCalibration(cap=cap, dial=dial, rig="sim", method="sim_sensor_models")


def default_sim_fit_errors_rad() -> dict[str, float]:
    """Max error [rad] of the default polynomials against the sim sensor models."""
    return {"cap": _fit(flex_volts, CAP_RANGE_RAD, 5)[1], "dial": _fit(pot_volts, DIAL_RANGE_RAD, 1)[1]}


class BreakerState:
    """Breaker state from volts: a Schmitt trigger with debounce, the firmware's rule.

    The state starts off (as on the board after reset); a level beyond a threshold that differs
    from the state must be seen on ``debounce_samples`` consecutive samples before the state
    follows.
    """

    def __init__(self, cal: BreakerCalibration) -> None:
        self.cal = cal
        self.state = False
        self._count = 0

    def reset(self) -> None:
        self.state = False
        self._count = 0

    def update(self, volts: float) -> bool:
        """Feed one sample [V]; returns the debounced state."""
        level = self.state
        if volts > self.cal.on_threshold_V:
            level = True
        elif volts < self.cal.off_threshold_V:
            level = False
        if level != self.state:
            self._count += 1
            if self._count >= self.cal.debounce_samples:
                self.state = level
                self._count = 0
        else:
            self._count = 0
        return self.state
