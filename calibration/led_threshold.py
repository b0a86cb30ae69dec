"""The finger LED's proximity threshold: chosen from score distributions at known distances
and written to the LED calibration file (:mod:`pbhw.calibration.led_threshold_file`).

The calibration's stations (:mod:`pbhw.calibration.led_stations`) give two populations of pixel
scores (:func:`pbhw.sensing.proximity_score.proximity_score`): **near**, surfaces at most
``near_max_m`` (1 cm) from the skin, and **far**, surfaces at least ``far_min_m`` (2 cm) away
or nothing at all. :func:`choose_threshold` takes the threshold that minimises the largest
error rate of any station; its **margin** is the distance to the nearer tail (0.1 % / 99.9 %
quantiles), negative where the tails overlap. No separation between near and far is a
:class:`~pbhw.errors.CalibrationError` saying what to change. The threshold holds only for the
exposure, gain and white balance it was measured with, which are locked and recorded. In
full: docs/proximity.md, "Calibrating the threshold".
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pbhw.calibration.calibration_file import CalibrationFile
from pbhw.calibration.led_threshold_file import (
    DEVICE,
    EXTRA_SCORE_PARAMS,
    FAR_MIN_M,
    KIND,
    NEAR_MAX_M,
    LedThreshold,
)
from pbhw.errors import CalibrationError
from pbhw.interfaces import ExposureSettings
from pbhw.samples import ImageSample
from pbhw.sensing.led_sync import FrameLabel, LabelledFrame
from pbhw.sensing.proximity import ProximityConfig, ProximityStatus, contact_position

TAIL_QUANTILE = 1e-3
"""Tail fraction whose quantiles define the margin (0.1 % / 99.9 %)."""


def on_frame_scores(
    frames: Sequence[ImageSample], labels: Mapping[int, LabelledFrame], config: ProximityConfig
) -> list[tuple[ImageSample, NDArray[np.float32]]]:
    """The smoothed score image of every LED-on frame of a run taken with nothing moving,
    against the nearest LED-off frames before and after it (as
    :class:`~pbhw.sensing.proximity_tracker.ProximityTracker` pairs them; frames not labelled ON or OFF are
    never used). Frames that the proximity code rejects (black, saturated, neighbours too far
    in time) are left out."""
    ordered = sorted(frames, key=lambda f: f.seq)
    kinds = [labels[f.seq].label if f.seq in labels else FrameLabel.UNKNOWN for f in ordered]
    out = []
    for i, (frame, kind) in enumerate(zip(ordered, kinds, strict=True)):
        if kind is not FrameLabel.ON:
            continue
        before = next((ordered[j] for j in range(i - 1, -1, -1) if kinds[j] is FrameLabel.OFF), None)
        after = next((ordered[j] for j in range(i + 1, len(ordered)) if kinds[j] is FrameLabel.OFF), None)
        result = contact_position(frame, before, after, config, keep_score=True)
        if result.status is not ProximityStatus.BAD_INPUT and result.score is not None:
            out.append((frame, result.score))
    return out


# ----------------------------------------------------------------------------- choice
@dataclass(frozen=True)
class ThresholdChoice:
    """The chosen threshold and the figures behind it (score units unless named).

    Attributes:
        threshold: The threshold.
        margin: Distance to the nearer tail (module doc); negative if the tails overlap.
        near_accuracy, far_accuracy: Fraction of near pixels above, far pixels at or below it,
            at the worst station of each.
        near_tail, far_tail: The near scores' 0.1th and the far scores' 99.9th percentile (of
            the worst station).
        noise_mean, noise_std: Mean and robust standard deviation of the far scores.
        n_near, n_far: Pixels in each population.
    """

    threshold: float
    margin: float
    near_accuracy: float
    far_accuracy: float
    near_tail: float
    far_tail: float
    noise_mean: float
    noise_std: float
    n_near: int
    n_far: int

    @property
    def margin_sigmas(self) -> float:
        """The margin in standard deviations of the noise."""
        return self.margin / self.noise_std if self.noise_std > 0.0 else math.inf


def _groups(scores: NDArray[np.floating[Any]] | Sequence[NDArray[np.floating[Any]]]) -> list[NDArray[np.float64]]:
    if isinstance(scores, np.ndarray):
        scores = [scores]
    return [np.sort(np.asarray(g, dtype=np.float64).ravel()) for g in scores if np.size(g)]


def choose_threshold(
    near_scores: NDArray[np.floating[Any]] | Sequence[NDArray[np.floating[Any]]],
    far_scores: NDArray[np.floating[Any]] | Sequence[NDArray[np.floating[Any]]],
    min_accuracy: float = 0.99,
) -> ThresholdChoice:
    """The threshold between near and far pixel scores (module doc), each given as one array or
    as one array per station. Error rates are taken per station and the worst station counts, so
    that the 1 cm station's tail is not diluted by any number of easy closer stations."""
    near_g, far_g = _groups(near_scores), _groups(far_scores)
    if not near_g or not far_g:
        raise CalibrationError(
            f"no {'near' if not near_g else 'far'} pixels to choose the threshold from: take frames with a "
            f"target at {NEAR_MAX_M * 100:.0f} cm or closer and at {FAR_MIN_M * 100:.0f} cm or farther"
        )
    far = np.sort(np.concatenate(far_g))
    near_med = min(float(np.median(g)) for g in near_g)
    far_med = max(float(np.median(g)) for g in far_g)
    noise_std = float(1.4826 * np.median(np.abs(far - np.median(far))))
    if near_med <= far_med:
        raise CalibrationError(
            f"no separation between near and far scores: the nearest-to-1-cm pixels' median {near_med:.4f} is not "
            f"above the far pixels' median {far_med:.4f}; is the LED lit during the on frames and the target in view?"
        )

    def near_err(t: NDArray[np.float64] | float) -> NDArray[np.float64]:  # worst station: near at or below t
        return np.max([np.searchsorted(g, t, side="right") / g.size for g in near_g], axis=0)

    def far_err(t: NDArray[np.float64] | float) -> NDArray[np.float64]:  # worst station: far above t
        return np.max([1.0 - np.searchsorted(g, t, side="right") / g.size for g in far_g], axis=0)

    grid = np.linspace(far_med, near_med, 4001)
    worst = np.maximum(near_err(grid), far_err(grid))
    best = np.flatnonzero(worst == worst.min())
    t = float(0.5 * (grid[best[0]] + grid[best[-1]]))  # the middle of an equally good stretch
    near_acc, far_acc = 1.0 - float(near_err(t)), 1.0 - float(far_err(t))
    near_tail = min(float(np.quantile(g, TAIL_QUANTILE)) for g in near_g)
    far_tail = max(float(np.quantile(g, 1.0 - TAIL_QUANTILE)) for g in far_g)
    choice = ThresholdChoice(
        threshold=t,
        margin=min(t - far_tail, near_tail - t),
        near_accuracy=near_acc,
        far_accuracy=far_acc,
        near_tail=near_tail,
        far_tail=far_tail,
        noise_mean=float(np.mean(far)),
        noise_std=noise_std,
        n_near=int(sum(g.size for g in near_g)),
        n_far=int(far.size),
    )
    if min(near_acc, far_acc) < min_accuracy:
        raise CalibrationError(
            f"no separation between near and far scores: the best threshold {t:.4f} labels only "
            f"{100 * near_acc:.2f} % of near and {100 * far_acc:.2f} % of far pixels right at the worst station "
            f"(need {100 * min_accuracy:.0f} %); noise std {noise_std:.4f}, near median {near_med:.4f}. Lock a "
            "longer exposure or a higher gain, or check that the target really was at the distances given"
        )
    if not 0.0 < t < 1.0:
        raise CalibrationError(f"threshold {t:.4f} is outside (0, 1): is gain_counts right for this camera?")
    return choice


def pixel_accuracy(
    score: NDArray[np.float32],
    distance_m: NDArray[np.floating[Any]] | float,
    threshold: float,
    near_max_m: float = NEAR_MAX_M,
    far_min_m: float = FAR_MIN_M,
) -> tuple[int, int, int, int]:
    """How a threshold labels one score image against the distance of each pixel's surface from
    the skin (an array of the image's shape, or one distance for a flat target; ``inf`` where
    nothing is in view): (near pixels, near pixels labelled near, far pixels, far pixels
    labelled far). Pixels between ``near_max_m`` and ``far_min_m`` are not counted."""
    d = np.broadcast_to(np.asarray(distance_m, dtype=np.float64), score.shape)
    above = score > np.float32(threshold)
    near, far = d <= near_max_m, d >= far_min_m
    return int(near.sum()), int((above & near).sum()), int(far.sum()), int((~above & far).sum())


# ----------------------------------------------------------------------------- procedure
STATION_TOLERANCE_M = 0.001
"""Largest difference between a station's measured and nominal distance [m]."""


def _class_distance(station: Any) -> float:
    """The distance [m] a station's pixels are classed by: the nominal one (the stage holds
    it to a few tens of micrometres, so a 10 mm station measured at 10.02 mm is still the
    1 cm station), ``inf`` with nothing near."""
    return math.inf if station.nominal_m is None else float(station.nominal_m)


LED_SEEN_SIGMAS = 5.0
"""The nearest station's median score must stand this many noise sigmas above the noise mean."""


@dataclass(frozen=True)
class StationSummary:
    """Score figures of one station.

    Attributes:
        name, purpose: As the station's.
        distance_m: The distance [m] its pixels are classed by (nominal; ``inf``: nothing near).
        measured_m: The distance [m] measured while it was held.
        on_frames: LED-on frames scored.
        median, p_low, p_high: Median, 0.1th and 99.9th percentile of its pixel scores.
        correct: Fraction of its pixels the threshold labels right (NaN between near and far).
        correct_default: The same with the sim default threshold.
    """

    name: str
    purpose: str
    distance_m: float
    measured_m: float
    on_frames: int
    median: float
    p_low: float
    p_high: float
    correct: float
    correct_default: float


@dataclass(frozen=True)
class LedCalibrationResult:
    """The outcome of one LED calibration.

    Attributes:
        threshold: The calibration to write.
        choice: The figures of the choice.
        stations: Per-station figures, in the order visited.
        scores: Each station's on-frame score images (for plots).
        validation_near_accuracy, validation_far_accuracy: Pixel accuracy on the held-out
            stations (NaN if there were none of that class).
    """

    threshold: LedThreshold
    choice: ThresholdChoice
    stations: tuple[StationSummary, ...]
    scores: tuple[tuple[NDArray[np.float32], ...], ...]
    validation_near_accuracy: float
    validation_far_accuracy: float

    def quality(self) -> dict[str, float]:
        c = self.choice
        return {
            "threshold": c.threshold,
            "margin": c.margin,
            "margin_sigmas": c.margin_sigmas,
            "noise_std": c.noise_std,
            "calibration_near_accuracy": c.near_accuracy,
            "calibration_far_accuracy": c.far_accuracy,
            "validation_near_accuracy": self.validation_near_accuracy,
            "validation_far_accuracy": self.validation_far_accuracy,
        }

    def to_file(self, rig: str, source: dict[str, Any] | None = None) -> CalibrationFile:
        stations = [
            {"distance_m": s.measured_m if math.isfinite(s.measured_m) else None, "purpose": s.purpose,
             "on_frames": s.on_frames, "median_score": s.median}
            for s in self.stations
        ]  # fmt: skip
        return CalibrationFile(
            kind=KIND,
            device=DEVICE,
            rig=rig,
            values=self.threshold.values(),
            method="led_stations",
            source={"stations": stations, **(source or {})},
            quality={k: v for k, v in self.quality().items() if math.isfinite(v)},
        )


def _class_correct(
    scores: Sequence[NDArray[np.float32]], distance_m: float, t: float, near: float, far: float
) -> float:
    if not scores or near < distance_m < far:
        return math.nan
    n_near = ok_near = n_far = ok_far = 0
    for s in scores:
        a, b, c, d = pixel_accuracy(s, distance_m, t, near, far)
        n_near, ok_near, n_far, ok_far = n_near + a, ok_near + b, n_far + c, ok_far + d
    return (ok_near + ok_far) / max(1, n_near + n_far)


def _check_stations_held(stations: Sequence[Any]) -> None:
    """CalibrationError for a station measured more than STATION_TOLERANCE_M [m] from its
    nominal distance (the stage did not reach it)."""
    for st in stations:
        if st.nominal_m is not None and abs(st.distance_m - st.nominal_m) > STATION_TOLERANCE_M:
            raise CalibrationError(
                f"station {st.nominal_m * 1e3:.1f} mm was held at {st.distance_m * 1e3:.2f} mm (more than "
                f"{STATION_TOLERANCE_M * 1e3:.1f} mm off): the stage did not reach it; check the surface height"
            )


def _calibration_pools(
    calib: Sequence[tuple[Any, tuple[NDArray[np.float32], ...]]], near_max_m: float, far_min_m: float
) -> tuple[list[NDArray[np.float32]], list[NDArray[np.float32]]]:
    """The near and far pixel scores of the calibration stations ``calib`` (station, score
    images), one flat array per scored station; CalibrationError when either class is empty."""
    near = [np.concatenate([s.ravel() for s in sc]) for st, sc in calib if sc and _class_distance(st) <= near_max_m]
    far = [np.concatenate([s.ravel() for s in sc]) for st, sc in calib if sc and _class_distance(st) >= far_min_m]
    if not near or not far:
        missing = f"at {near_max_m * 1e3:.0f} mm or closer" if not near else f"at {far_min_m * 1e3:.0f} mm or farther"
        raise CalibrationError(f"no scored calibration frames with the target {missing}; add such stations")
    return near, far


def _check_led_seen(
    stations: Sequence[Any],
    scores: Sequence[tuple[NDArray[np.float32], ...]],
    calib: Sequence[tuple[Any, tuple[NDArray[np.float32], ...]]],
    far: Sequence[NDArray[np.float32]],
) -> None:
    """CalibrationError unless the nearest scored calibration station's median score stands
    LED_SEEN_SIGMAS noise sigmas (robust std of the ``far`` scores) above their mean."""
    far_all = np.concatenate(far)
    noise_mean = float(np.mean(far_all))
    noise_std = float(1.4826 * np.median(np.abs(far_all - np.median(far_all))))
    nearest = min((st for st, sc in calib if sc), key=_class_distance)
    nearest_median = float(np.median(np.concatenate([s.ravel() for s in scores[list(stations).index(nearest)]])))
    if nearest_median <= noise_mean + LED_SEEN_SIGMAS * noise_std:
        raise CalibrationError(
            f"the LED was never seen blinking: with the target at {_class_distance(nearest) * 1e3:.1f} mm the median "
            f"score is {nearest_median:.4f}, within {LED_SEEN_SIGMAS:g} noise sigmas ({noise_std:.4f}) of the noise "
            "floor; check that the LED lights, faces the skin, and that the target really is in front of the finger"
        )


def _station_summary(
    st: Any, sc: tuple[NDArray[np.float32], ...], threshold: float, default_t: float, near: float, far: float
) -> StationSummary:
    """The score figures of station ``st`` from its score images ``sc``, classed by ``threshold``
    and by the default threshold ``default_t`` (``near``, ``far``: the class limits [m])."""
    flat = np.concatenate([s.ravel() for s in sc]) if sc else np.zeros(0, np.float32)
    q = np.quantile(flat, [TAIL_QUANTILE, 0.5, 1.0 - TAIL_QUANTILE]) if flat.size else [math.nan] * 3
    return StationSummary(
        name=st.name,
        purpose=st.purpose,
        distance_m=_class_distance(st),
        measured_m=st.distance_m,
        on_frames=len(sc),
        median=float(q[1]),
        p_low=float(q[0]),
        p_high=float(q[2]),
        correct=_class_correct(sc, _class_distance(st), threshold, near, far),
        correct_default=_class_correct(sc, _class_distance(st), default_t, near, far),
    )


def _validation_accuracy(
    stations: Sequence[Any],
    scores: Sequence[tuple[NDArray[np.float32], ...]],
    threshold: float,
    near: float,
    far: float,
) -> tuple[float, float]:
    """Pixel accuracy (near, far) of ``threshold`` over the validation stations' score images
    (NaN for a class without pixels; ``near``, ``far``: the class limits [m])."""
    val = {"near": [0, 0], "far": [0, 0]}
    for st, sc in zip(stations, scores, strict=True):
        if st.purpose == "validation":
            for s in sc:
                a, b, c, d = pixel_accuracy(s, _class_distance(st), threshold, near, far)
                val["near"][0] += a
                val["near"][1] += b
                val["far"][0] += c
                val["far"][1] += d
    return (
        val["near"][1] / val["near"][0] if val["near"][0] else math.nan,
        val["far"][1] / val["far"][0] if val["far"][0] else math.nan,
    )


def calibrate_led_threshold(
    stations: Sequence[Any],
    labels: Mapping[int, LabelledFrame],
    exposure: ExposureSettings,
    config: ProximityConfig | None = None,
    *,
    width_px: int,
    height_px: int,
    min_accuracy: float = 0.99,
    near_max_m: float = NEAR_MAX_M,
    far_min_m: float = FAR_MIN_M,
) -> LedCalibrationResult:
    """Choose the threshold from the calibration stations' pixel scores and check it on the
    validation stations (:class:`pbhw.calibration.led_stations.Station` objects: ``nominal_m``,
    ``distance_m``, ``purpose``, ``frames``, ``name``). A station measured more than 1 mm from
    its nominal distance is an error; pixels are classed by the nominal one."""
    cfg = config or ProximityConfig()
    _check_stations_held(stations)
    scores = [tuple(s for _, s in on_frame_scores(st.frames, labels, cfg)) for st in stations]
    if not any(scores):
        raise CalibrationError(
            "no frame was labelled LED-on between two LED-off frames: the LED was never seen blinking; check the "
            "board's LED edges (clock), that the camera's frame rate is at least twice the blink rate, and hold "
            "each station for a few blink periods (--hold-s)"
        )
    calib = [(st, sc) for st, sc in zip(stations, scores, strict=True) if st.purpose == "calibration"]
    near, far = _calibration_pools(calib, near_max_m, far_min_m)
    _check_led_seen(stations, scores, calib, far)
    choice = choose_threshold(near, far, min_accuracy)
    default_t = ProximityConfig().threshold
    summaries = [
        _station_summary(st, sc, choice.threshold, default_t, near_max_m, far_min_m)
        for st, sc in zip(stations, scores, strict=True)
    ]
    validation_near_accuracy, validation_far_accuracy = _validation_accuracy(
        stations, scores, choice.threshold, near_max_m, far_min_m
    )
    threshold = LedThreshold(
        threshold=choice.threshold,
        margin=choice.margin,
        gain_counts=cfg.gain_counts,
        blur_px=cfg.blur_px,
        score_params={k: float(getattr(cfg, k)) for k in EXTRA_SCORE_PARAMS if hasattr(cfg, k)},
        exposure=exposure,
        width_px=width_px,
        height_px=height_px,
        near_max_m=near_max_m,
        far_min_m=far_min_m,
    )
    return LedCalibrationResult(
        threshold=threshold,
        choice=choice,
        stations=tuple(summaries),
        scores=tuple(scores),
        validation_near_accuracy=validation_near_accuracy,
        validation_far_accuracy=validation_far_accuracy,
    )
