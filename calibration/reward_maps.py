"""Reward-sensor maps: raw sensor-board counts to physical values, measured against references.

The same procedure runs on the bench and in sim; only the two things it talks to differ:

* a :class:`CountsSource` gives fresh raw samples ``(flex, pot, breaker)`` in 12-bit counts
  (:class:`pbhw.calibration.reward_readings.BoardCounts` reads them from the board link, over
  serial on the bench and over the wire-level mock's pty in sim);
* a :class:`ReferenceSetter` puts a sensor's object at a reference angle and holds it there (on
  the bench the operator, prompted; in sim the object's joint,
  :class:`pbhw.sim.reward_references.SimJointReference`).

For the cap (flex sensor) and the dial (potentiometer) the object is held at each reference
angle in turn, the median of a few samples taken, and the angle [rad] fitted as a polynomial of
the counts (:func:`fit_angle_map`): the degree (1 .. ``max_degree``) is the lowest one whose
leave-one-out error on the interior references is (within a hair) the smallest among the fits
that are monotonic over the measured counts range, so the map neither underfits the flex
divider's curve nor wiggles between references. Readings whose counts do not change
monotonically with the angle, too few or too narrowly spread references, a fit that is not
monotonic over its range, or one whose held-out error exceeds ``max_error_rad`` are each a
:class:`~pbhw.errors.CalibrationError` saying what to do.

For the breaker, samples with it off and on give the two output levels and the noise on them;
the hysteresis band (:func:`fit_breaker`) is centred between the levels and at least
``hysteresis_fraction`` of their span wide, widened to ``2 * noise_sigmas`` noise standard
deviations so that noise alone can never carry a slowly swept input from one threshold to the
other (no chatter), and each threshold keeps ``noise_sigmas`` sigmas from the level beside it.

The result is a :class:`~pbhw.drivers.board_calibration.RewardCalibration`, written as the
board's ``reward_sensors`` calibration file (the file the serial and CAN drivers load).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.polynomial import Polynomial
from numpy.typing import NDArray

from pbhw.calibration.calibration_file import CalibrationFile
from pbhw.drivers.board_calibration import (
    ADC_COUNTS_FULL_SCALE,
    ADC_VREF_V,
    CAP_RANGE_RAD,
    DIAL_RANGE_RAD,
    KIND,
    BreakerCalibration,
    RewardCalibration,
    SensorPolynomial,
    monotonic_sign,
)
from pbhw.errors import CalibrationError

ANGLE_SENSORS = ("cap", "dial")
SENSORS = (*ANGLE_SENSORS, "breaker")
CHANNEL = {"cap": 0, "dial": 1, "breaker": 2}
"""Column of each sensor in a raw sample (flex on A0, potentiometer on A1, breaker on A2)."""
SENSOR_RANGE_RAD = {"cap": CAP_RANGE_RAD, "dial": DIAL_RANGE_RAD}
"""Mechanical range of each angle sensor's object [rad] (the sim joints' ranges)."""
BREAKER_STATES_RAD = {"off": -0.2618, "on": 0.2618}
"""Rocker angle [rad] of the breaker at its off and on stops (sim/assets/objects/breaker.xml)."""
METHOD = "reference_angles"
PARSIMONY_RAD = math.radians(0.01)
"""A higher polynomial degree must beat a lower one's held-out error by more than this [rad]."""


class CountsSource(Protocol):
    """Fresh raw samples of the sensor board."""

    def read_counts(self, n: int) -> NDArray[np.int64]:
        """``n`` samples (n, 3) of (flex, pot, breaker) counts, all taken after the call began."""
        ...


class ReferenceSetter(Protocol):
    """Puts a sensor's object at a reference and holds it until the next call."""

    def hold(self, sensor: str, angle_rad: float) -> None:
        """Set ``sensor``'s object (``cap``, ``dial`` or ``breaker``) to ``angle_rad`` [rad]
        and return once it is held there."""
        ...


Session = Callable[[str], AbstractContextManager[tuple[CountsSource, ReferenceSetter]]]
"""Opens the counts source and the reference setter that measure one sensor (in sim each task
object lives in its own scene; on the bench one board carries all three)."""


@dataclass(frozen=True)
class ReferenceReading:
    """The raw readings of one sensor held at one reference.

    Attributes:
        angle_rad: The reference angle [rad].
        counts: Median of the samples [counts].
        counts_std: Standard deviation of the samples [counts].
        n: Samples taken.
    """

    angle_rad: float
    counts: float
    counts_std: float
    n: int


@dataclass(frozen=True)
class AngleFit:
    """A fitted counts -> angle map of one sensor.

    Attributes:
        sensor: ``cap`` or ``dial``.
        poly: The map (coefficients in counts, lowest power first) and its counts range.
        degree: The polynomial degree chosen.
        readings: The references it was fitted to.
        max_residual_rad: Largest |fit - reference| over the references [rad].
        loo_max_error_rad: Largest leave-one-out error over the interior references [rad]
            (each predicted by the fit to all the others): the held-out accuracy between
            references.
        loo_by_degree_rad: Leave-one-out error of each monotonic candidate degree [rad].
        slope_sign: +1 if the angle rises with the counts, -1 if it falls.
    """

    sensor: str
    poly: SensorPolynomial
    degree: int
    readings: tuple[ReferenceReading, ...]
    max_residual_rad: float
    loo_max_error_rad: float
    loo_by_degree_rad: dict[int, float]
    slope_sign: int


@dataclass(frozen=True)
class BreakerFit:
    """Breaker levels and the thresholds chosen from them.

    Attributes:
        off_level_V, on_level_V: Median output with the breaker off and on [V].
        noise_V: Standard deviation of the output about its level [V] (robust, the larger of
            the two states').
        calibration: Thresholds and debounce.
        n_off, n_on: Samples taken in each state.
    """

    off_level_V: float
    on_level_V: float
    noise_V: float
    calibration: BreakerCalibration
    n_off: int
    n_on: int

    @property
    def band_V(self) -> float:
        """Width of the hysteresis band [V]."""
        return self.calibration.on_threshold_V - self.calibration.off_threshold_V


@dataclass(frozen=True)
class RewardPlan:
    """What to measure.

    Attributes:
        references_rad: Reference angles [rad] of each angle sensor.
        samples_per_reference: Samples averaged (median) at each reference.
        breaker_samples: Samples taken in each breaker state.
        max_degree: Highest polynomial degree tried.
        max_error_rad: Largest acceptable leave-one-out error [rad] (1 deg).
        hysteresis_fraction: Smallest hysteresis band as a fraction of the breaker's span.
        noise_sigmas: Noise standard deviations kept between thresholds and levels.
        debounce_samples: Consecutive samples before the breaker state follows (the firmware's 3).
    """

    references_rad: dict[str, tuple[float, ...]] = field(default_factory=lambda: default_references())
    samples_per_reference: int = 8
    breaker_samples: int = 40
    max_degree: int = 5
    max_error_rad: float = math.radians(1.0)
    hysteresis_fraction: float = 0.25
    noise_sigmas: float = 6.0
    debounce_samples: int = 3


def default_references(n: int = 12) -> dict[str, tuple[float, ...]]:
    """``n`` evenly spaced reference angles over each angle sensor's range [rad]."""
    return {s: tuple(float(a) for a in np.linspace(*SENSOR_RANGE_RAD[s], n)) for s in ANGLE_SENSORS}


@dataclass(frozen=True)
class RewardCalibrationResult:
    """The outcome of one run.

    Attributes:
        calibration: The maps, ready to write.
        fits: The angle fits by sensor.
        breaker: The breaker fit.
    """

    calibration: RewardCalibration
    fits: dict[str, AngleFit]
    breaker: BreakerFit

    def quality(self) -> dict[str, Any]:
        """Figures of merit for the file's ``quality``."""
        q: dict[str, Any] = {}
        for s, f in self.fits.items():
            q[f"{s}_degree"] = f.degree
            q[f"{s}_max_residual_deg"] = math.degrees(f.max_residual_rad)
            q[f"{s}_loo_max_error_deg"] = math.degrees(f.loo_max_error_rad)
        b = self.breaker
        q.update(breaker_off_level_V=b.off_level_V, breaker_on_level_V=b.on_level_V, breaker_noise_V=b.noise_V)
        q["breaker_band_V"] = b.band_V
        return q

    def source(self) -> dict[str, Any]:
        """The data the maps were computed from, for the file's ``source``."""
        return {
            s: [
                {"angle_rad": r.angle_rad, "counts": r.counts, "counts_std": r.counts_std, "n": r.n} for r in f.readings
            ]
            for s, f in self.fits.items()
        } | {"breaker": {"off_level_V": self.breaker.off_level_V, "on_level_V": self.breaker.on_level_V}}

    def to_file(self, device: str, rig: str) -> CalibrationFile:
        """The board's ``reward_sensors`` calibration file."""
        calib = self.calibration.to_file(device, rig, METHOD, self.quality())
        return dataclasses.replace(calib, source=self.source())


# ----------------------------------------------------------------------------- angle maps
def _check_readings(sensor: str, readings: Sequence[ReferenceReading], plan_min: int, span_rad: float | None) -> None:
    angles = np.array([r.angle_rad for r in readings])
    if len(np.unique(np.round(angles, 9))) < plan_min:
        raise CalibrationError(
            f"{sensor}: {len(np.unique(np.round(angles, 9)))} distinct reference angles, need at least {plan_min}; "
            "take more reference angles over the sensor's range"
        )
    if span_rad is not None and np.ptp(angles) < 0.8 * span_rad:
        raise CalibrationError(
            f"{sensor}: reference angles span {math.degrees(float(np.ptp(angles))):.1f} deg of its "
            f"{math.degrees(span_rad):.1f} deg range; spread them over at least 80 % of the range"
        )
    order = np.argsort(angles)
    counts = np.array([readings[i].counts for i in order])
    steps = np.diff(counts)
    if np.ptp(counts) < 2.0 * len(readings):
        raise CalibrationError(
            f"{sensor}: the counts hardly change over the references ({counts.min():.0f} .. {counts.max():.0f}); "
            "is the sensor connected, and is this the right channel?"
        )
    sign = 1.0 if counts[-1] > counts[0] else -1.0
    bad = np.nonzero(steps * sign <= 0.0)[0]
    if bad.size:
        i = int(bad[0])
        a0, a1 = readings[order[i]].angle_rad, readings[order[i + 1]].angle_rad
        raise CalibrationError(
            f"{sensor}: counts are not monotonic in the angle: {math.degrees(a0):.1f} deg reads {counts[i]:.0f}, "
            f"{math.degrees(a1):.1f} deg reads {counts[i + 1]:.0f} counts; check that each reference angle was "
            "really set and held, and the sensor's wiring"
        )


def _polyfit(counts: NDArray[np.float64], angles: NDArray[np.float64], degree: int) -> Polynomial:
    return Polynomial.fit(counts, angles, degree).convert()


def fit_angle_map(
    sensor: str,
    readings: Sequence[ReferenceReading],
    *,
    max_degree: int = 5,
    max_error_rad: float = math.radians(1.0),
    min_references: int = 5,
    range_rad: tuple[float, float] | None = None,
) -> AngleFit:
    """Fit angle [rad] = poly(counts) to ``readings`` (module doc: degree by leave-one-out among
    monotonic fits).

    Args:
        sensor: Name for messages and the result.
        readings: One reading per reference angle.
        max_degree: Highest degree tried (at most len(readings) - 2).
        max_error_rad: Largest acceptable leave-one-out error [rad].
        min_references: Fewest distinct reference angles accepted.
        range_rad: The sensor's range [rad]: the references must cover 80 % of it.
    """
    _check_readings(
        sensor, readings, max(min_references, 3), None if range_rad is None else range_rad[1] - range_rad[0]
    )
    angles = np.array([r.angle_rad for r in readings], dtype=float)
    counts = np.array([r.counts for r in readings], dtype=float)
    lo, hi = float(counts.min()), float(counts.max())
    top = min(max_degree, len(readings) - 2)
    loo: dict[int, float] = {}
    for degree in range(1, top + 1):
        if monotonic_sign(_polyfit(counts, angles, degree), (lo, hi)) == 0:
            continue
        errors = []
        # Interior references only: the two ends bound the range the map is used over, and
        # leaving one out would measure extrapolation beyond it, which never happens in use.
        for i in np.argsort(angles)[1:-1]:
            keep = np.arange(len(readings)) != i
            p = _polyfit(counts[keep], angles[keep], degree)
            errors.append(abs(float(p(counts[i])) - angles[i]))
        loo[degree] = max(errors)
    if not loo:
        raise CalibrationError(
            f"{sensor}: no polynomial of degree 1..{top} is monotonic over {lo:.0f} .. {hi:.0f} counts; "
            "a non-monotonic map would read two angles from one count: check the references and the sensor"
        )
    # The lowest degree within a hair (10 %, 0.01 deg) of the best: quantisation and noise
    # should not buy a higher degree that only fits them.
    best = min(loo.values())
    degree = min(d for d in loo if loo[d] <= 1.1 * best + PARSIMONY_RAD)
    if loo[degree] > max_error_rad:
        raise CalibrationError(
            f"{sensor}: the best map (degree {degree}) recovers held-out references only to "
            f"{math.degrees(loo[degree]):.2f} deg (limit {math.degrees(max_error_rad):.2f} deg); add reference "
            "angles, or check that they were set accurately"
        )
    poly = _polyfit(counts, angles, degree)
    sign = monotonic_sign(poly, (lo, hi))
    coeffs = tuple(float(c) for c in poly.coef)
    fitted = SensorPolynomial(coeffs, (math.floor(lo), math.ceil(hi)))
    return AngleFit(
        sensor=sensor,
        poly=fitted,
        degree=degree,
        readings=tuple(readings),
        max_residual_rad=float(np.max(np.abs(poly(counts) - angles))),
        loo_max_error_rad=loo[degree],
        loo_by_degree_rad=loo,
        slope_sign=sign,
    )


# ----------------------------------------------------------------------------- breaker
def fit_breaker(
    off_volts: Sequence[float] | NDArray[np.float64],
    on_volts: Sequence[float] | NDArray[np.float64],
    *,
    hysteresis_fraction: float = 0.25,
    noise_sigmas: float = 6.0,
    debounce_samples: int = 3,
    min_samples: int = 10,
) -> BreakerFit:
    """Thresholds of the breaker's Schmitt trigger from its output off and on (module doc)."""
    off, on = np.asarray(off_volts, dtype=float), np.asarray(on_volts, dtype=float)
    if min(off.size, on.size) < min_samples:
        raise CalibrationError(
            f"breaker: {off.size} samples off and {on.size} on, need at least {min_samples} in each state"
        )
    if not (np.isfinite(off).all() and np.isfinite(on).all()):
        raise CalibrationError("breaker: non-finite voltage readings")
    off_level, on_level = float(np.median(off)), float(np.median(on))
    # Robust spread (MAD; a plain std would take contact bounce for noise) of each state, the
    # larger of the two: a level at a rail (0 V off) is clipped and shows less noise than there is.
    noise = float(1.4826 * max(np.median(np.abs(off - off_level)), np.median(np.abs(on - on_level))))
    span = on_level - off_level
    if span <= 2.0 * noise_sigmas * noise or span < 0.25:
        raise CalibrationError(
            f"breaker: output {off_level:.2f} V off and {on_level:.2f} V on (noise {noise:.3f} V): no clear state "
            "change; was the breaker really switched off, then on? (on must read higher than off)"
        )
    half = max(0.5 * hysteresis_fraction * span, noise_sigmas * noise)
    room = 0.5 * span - noise_sigmas * noise  # each threshold keeps noise_sigmas from its level
    if half > room:
        raise CalibrationError(
            f"breaker: noise {noise:.3f} V is too large for its {span:.2f} V span: a band of {2 * half:.2f} V "
            f"would come within {noise_sigmas:g} sigma of a level; filter the breaker line or lower the noise"
        )
    mid = 0.5 * (off_level + on_level)
    cal = BreakerCalibration(on_threshold_V=mid + half, off_threshold_V=mid - half, debounce_samples=debounce_samples)
    return BreakerFit(off_level, on_level, noise, cal, int(off.size), int(on.size))


# ----------------------------------------------------------------------------- procedure
Feedback = Callable[[str], None]


def measure_references(
    sensor: str,
    references_rad: Sequence[float],
    source: CountsSource,
    setter: ReferenceSetter,
    samples: int,
    feedback: Feedback | None = None,
) -> list[ReferenceReading]:
    """Hold ``sensor`` at each reference in turn and read its channel (median of ``samples``)."""
    channel = CHANNEL[sensor]
    out = []
    for i, angle in enumerate(references_rad):
        setter.hold(sensor, float(angle))
        counts = source.read_counts(samples)[:, channel].astype(float)
        reading = ReferenceReading(float(angle), float(np.median(counts)), float(np.std(counts)), int(counts.size))
        out.append(reading)
        if feedback is not None:
            feedback(
                f"{sensor} {i + 1}/{len(references_rad)}: {math.degrees(angle):7.2f} deg -> "
                f"{reading.counts:7.1f} counts (std {reading.counts_std:.2f})"
            )
    return out


def measure_breaker(
    source: CountsSource, setter: ReferenceSetter, samples: int, feedback: Feedback | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Breaker output [V] with it held off, then on."""
    volts = {}
    for state, angle in BREAKER_STATES_RAD.items():
        setter.hold("breaker", angle)
        counts = source.read_counts(samples)[:, CHANNEL["breaker"]].astype(float)
        volts[state] = counts * ADC_VREF_V / ADC_COUNTS_FULL_SCALE
        if feedback is not None:
            feedback(f"breaker {state}: {np.median(volts[state]):.3f} V (std {np.std(volts[state]):.3f})")
    return volts["off"], volts["on"]


def calibrate_reward_sensors(
    session: Session, plan: RewardPlan | None = None, feedback: Feedback | None = None
) -> RewardCalibrationResult:
    """Measure and fit every reward sensor (module doc); raises CalibrationError for bad input."""
    plan = plan or RewardPlan()
    fits: dict[str, AngleFit] = {}
    for sensor in ANGLE_SENSORS:
        refs = plan.references_rad.get(sensor, ())
        if len(refs) < 5:
            raise CalibrationError(
                f"{sensor}: {len(refs)} reference angles given, need at least 5 over the sensor's range"
            )
        with session(sensor) as (source, setter):
            readings = measure_references(sensor, refs, source, setter, plan.samples_per_reference, feedback)
        fits[sensor] = fit_angle_map(
            sensor,
            readings,
            max_degree=plan.max_degree,
            max_error_rad=plan.max_error_rad,
            range_rad=SENSOR_RANGE_RAD[sensor],
        )
        if feedback is not None:
            f = fits[sensor]
            feedback(
                f"{sensor}: degree {f.degree}, max residual {math.degrees(f.max_residual_rad):.3f} deg, "
                f"leave-one-out {math.degrees(f.loo_max_error_rad):.3f} deg"
            )
    with session("breaker") as (source, setter):
        off, on = measure_breaker(source, setter, plan.breaker_samples, feedback)
    breaker = fit_breaker(
        off,
        on,
        hysteresis_fraction=plan.hysteresis_fraction,
        noise_sigmas=plan.noise_sigmas,
        debounce_samples=plan.debounce_samples,
    )
    calibration = RewardCalibration(cap=fits["cap"].poly, dial=fits["dial"].poly, breaker=breaker.calibration)
    return RewardCalibrationResult(calibration=calibration, fits=fits, breaker=breaker)


__all__ = [
    "ANGLE_SENSORS",
    "KIND",
    "SENSORS",
    "AngleFit",
    "BreakerFit",
    "CountsSource",
    "ReferenceReading",
    "ReferenceSetter",
    "RewardCalibrationResult",
    "RewardPlan",
    "calibrate_reward_sensors",
    "default_references",
    "fit_angle_map",
    "fit_breaker",
]
