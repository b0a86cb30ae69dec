"""The paper's evaluation metrics (Table II, Fig. 6, Table III).

* success rate with a 95 % Wilson score interval;
* per trial, the maximum end-effector acceleration on x, y and z, from the measured motion
  (the finite-difference acceleration of the measured end-effector velocity, low-pass
  filtered), then mean +- std over trials;
* duration, mean +- std over all trials (a failed trial counts with the time it ended: a
  timeout at the time limit, a reflex when the arm stopped) and over the successful trials
  only (the time a success takes; NaN where there is none). The two differ where a method
  fails early: a trial stopped by a reflex after 1.5 s shortens the first mean.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from pbhw.errors import InvalidArgumentError
from pbhw.samples import FloatArray


def wilson_interval(successes: int, trials: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95 % by default)."""
    if trials < 1:
        raise InvalidArgumentError(f"trials must be >= 1, got {trials}")
    if not 0 <= successes <= trials:
        raise InvalidArgumentError(f"successes must be in [0, {trials}], got {successes}")
    p = successes / trials
    denom = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == trials else min(1.0, centre + half)
    return low, high


def lowpass(x: ArrayLike, dt_s: float, cutoff_Hz: float) -> FloatArray:
    """Zero-phase first-order low-pass of samples along axis 0 (a forward then a backward
    pass of y[i] = y[i-1] + alpha (x[i] - y[i-1]), alpha = dt / (dt + 1 / (2 pi fc)))."""
    alpha = dt_s / (dt_s + 1.0 / (2.0 * math.pi * cutoff_Hz))
    y = np.array(x, dtype=float)
    for i in range(1, len(y)):
        y[i] = y[i - 1] + alpha * (y[i] - y[i - 1])
    for i in range(len(y) - 2, -1, -1):
        y[i] = y[i + 1] + alpha * (y[i] - y[i + 1])
    return y


def max_abs_acceleration(v_m_s: ArrayLike, dt_s: float, cutoff_Hz: float = 10.0) -> FloatArray:
    """Per-axis maximum |acceleration| (3,) in [m/s^2] of a measured velocity series (N, 3)
    sampled every ``dt_s``: the velocity is low-pass filtered (zero phase, ``cutoff_Hz``),
    differentiated, and the derivative filtered again."""
    v = np.asarray(v_m_s, dtype=float)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3:
        raise InvalidArgumentError(f"velocity series must be (N >= 3, 3), got {v.shape}")
    a = np.gradient(lowpass(v, dt_s, cutoff_Hz), dt_s, axis=0)
    return np.abs(lowpass(a, dt_s, cutoff_Hz)).max(axis=0)


@dataclass(frozen=True)
class TrialOutcome:
    """What one trial contributes to the metrics."""

    success: bool
    duration_s: float
    max_accel_m_s2: FloatArray  # (3,) x, y, z
    cause: str = ""  # why it failed ("" on success): reflex, safety stop, sensor fault, timeout


@dataclass(frozen=True)
class Summary:
    """Metrics over the trials of one task x method x ablation."""

    trials: int
    successes: int
    success_rate: float
    wilson95: tuple[float, float]
    max_accel_mean: FloatArray
    max_accel_std: FloatArray
    duration_mean_s: float
    duration_std_s: float
    success_duration_mean_s: float
    success_duration_std_s: float


def summarize(outcomes: list[TrialOutcome]) -> Summary:
    """Table II's figures over ``outcomes`` (population std, as over a fixed set of trials)."""
    if not outcomes:
        raise InvalidArgumentError("no trials to summarize")
    n = len(outcomes)
    k = sum(o.success for o in outcomes)
    acc = np.array([o.max_accel_m_s2 for o in outcomes], dtype=float)
    dur = np.array([o.duration_s for o in outcomes], dtype=float)
    ok = dur[[o.success for o in outcomes]]
    return Summary(
        trials=n,
        successes=k,
        success_rate=k / n,
        wilson95=wilson_interval(k, n),
        max_accel_mean=acc.mean(axis=0),
        max_accel_std=acc.std(axis=0),
        duration_mean_s=float(dur.mean()),
        duration_std_s=float(dur.std()),
        success_duration_mean_s=float(ok.mean()) if ok.size else math.nan,
        success_duration_std_s=float(ok.std()) if ok.size else math.nan,
    )
