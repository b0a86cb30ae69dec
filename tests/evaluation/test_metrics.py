"""Evaluation metrics against independent truths: the Wilson interval against its textbook
values and a brute-force coverage check, the acceleration metric against an analytic motion."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pbhw.evaluation.metrics import TrialOutcome, lowpass, max_abs_acceleration, summarize, wilson_interval


def test_wilson_interval_known_values() -> None:
    # Wilson (1927) / Newcombe (1998) example: 81 of 263 -> (0.2553, 0.3662).
    lo, hi = wilson_interval(81, 263)
    assert (round(lo, 4), round(hi, 4)) == (0.2553, 0.3662)
    # All successes: the upper bound is 1 and the lower bound (n/(n+z^2)) is below it.
    lo, hi = wilson_interval(25, 25)
    assert hi == 1.0 and abs(lo - 25 / (25 + 1.959963984540054**2)) < 1e-12
    assert wilson_interval(0, 25)[0] == 0.0


def test_wilson_interval_coverage_is_near_nominal() -> None:
    """Exact coverage over the binomial for 25 trials: never far below 95 %, and about 95 %
    on average over p (the Wilson interval's known behaviour)."""
    n = 25
    coverages = []
    for p in np.linspace(0.05, 0.95, 91):
        cover = 0.0
        for k in range(n + 1):
            lo, hi = wilson_interval(k, n)
            if lo <= p <= hi:
                cover += math.comb(n, k) * p**k * (1 - p) ** (n - k)
        coverages.append(cover)
    assert min(coverages) > 0.89
    assert abs(float(np.mean(coverages)) - 0.95) < 0.01


def test_wilson_interval_bad_input() -> None:
    with pytest.raises(ValueError, match="trials must be >= 1"):
        wilson_interval(0, 0)
    with pytest.raises(ValueError, match="successes must be in"):
        wilson_interval(5, 3)


def test_max_acceleration_of_a_sine_motion() -> None:
    """v = A w cos(w t) has |a| max A w^2 on that axis; noise at 1 kHz is filtered out."""
    dt, w, A = 1e-3, 2 * math.pi * 0.5, 0.1
    t = np.arange(0, 4, dt)
    v = np.zeros((len(t), 3))
    v[:, 1] = A * w * np.cos(w * t)
    v += np.random.default_rng(1).normal(0, 1e-4, v.shape)
    a_max = max_abs_acceleration(v, dt, cutoff_Hz=10.0)
    assert abs(a_max[1] - A * w * w) < 0.05 * A * w * w
    assert a_max[0] < 0.2 * A * w * w and a_max[2] < 0.2 * A * w * w


def test_lowpass_is_zero_phase() -> None:
    x = np.sin(np.linspace(0, 4 * math.pi, 2000))
    y = lowpass(x, 1e-3, 20.0)
    assert abs(int(np.argmax(y[:1000])) - int(np.argmax(x[:1000]))) <= 2


def test_summarize() -> None:
    outcomes = [
        TrialOutcome(True, 10.0, np.array([1.0, 2.0, 3.0])),
        TrialOutcome(False, 14.0, np.array([3.0, 2.0, 1.0]), cause="reflex"),
    ]
    s = summarize(outcomes)
    assert (s.trials, s.successes, s.success_rate) == (2, 1, 0.5)
    np.testing.assert_allclose(s.max_accel_mean, [2.0, 2.0, 2.0])
    np.testing.assert_allclose(s.max_accel_std, [1.0, 0.0, 1.0])
    assert (s.duration_mean_s, s.duration_std_s) == (12.0, 2.0)
    # Over the successes only: a failure's early stop does not shorten the time a success takes.
    assert (s.success_duration_mean_s, s.success_duration_std_s) == (10.0, 0.0)


def test_summarize_success_duration_is_over_successes_only() -> None:
    """A method that fails fast (a reflex at 1.5 s) looks faster over all trials than over
    its successes; with no success the success duration is NaN, not 0."""
    acc = np.zeros(3)
    fast_fail = [TrialOutcome(True, 4.0, acc), TrialOutcome(True, 5.0, acc), TrialOutcome(False, 1.5, acc, "reflex")]
    s = summarize(fast_fail)
    assert s.duration_mean_s == pytest.approx(3.5)
    assert s.success_duration_mean_s == pytest.approx(4.5)
    assert s.success_duration_std_s == pytest.approx(0.5)
    none = summarize([TrialOutcome(False, 10.0, acc, "timeout")])
    assert math.isnan(none.success_duration_mean_s) and math.isnan(none.success_duration_std_s)
