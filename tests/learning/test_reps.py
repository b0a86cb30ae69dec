"""Episodic REPS (pbhw.learning.reps): KL = ε after each update, quadratic convergence, seeding, floors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pbhw.learning.reps import REPS, reps_dual, reps_weights, sample_kl, solve_eta


@pytest.mark.parametrize("epsilon", [0.1, 0.5, 1.0, 2.0])
def test_sample_kl_equals_epsilon_after_each_update(epsilon: float) -> None:
    rng = np.random.default_rng(1)
    reps = REPS(np.zeros(300), 1.0, epsilon=epsilon, seed=2)
    for _ in range(5):
        X = reps.ask(50)
        R = -np.sum(X**2, axis=1) * 1e3 + rng.normal(size=50)  # large returns: max-subtraction
        upd = reps.tell(X, R)
        assert abs(upd.kl - epsilon) < 1e-3
        assert upd.kl == pytest.approx(sample_kl(upd.weights))
        assert upd.weights.sum() == pytest.approx(1.0)


def test_eta_minimises_the_dual() -> None:
    R = np.random.default_rng(3).normal(size=40) * 5 + 100
    eta = solve_eta(R, 0.5)
    g = reps_dual(eta, R, 0.5)
    assert g <= reps_dual(eta * 1.01, R, 0.5) and g <= reps_dual(eta / 1.01, R, 0.5)
    assert np.all(np.isfinite(reps_weights(1e-12, R)))  # no overflow for tiny η


def test_quadratic_10d_converges() -> None:
    """10-D diagonal quadratic, 20 iterations of 50 samples: within 1e-2 of the optimum value."""
    for seed in range(5):
        rng = np.random.default_rng(100 + seed)
        opt, a = rng.uniform(-1, 1, 10), np.linspace(1, 10, 10)

        def f(X: np.ndarray, opt: np.ndarray = opt, a: np.ndarray = a) -> np.ndarray:
            return -np.sum(a * (X - opt) ** 2, axis=-1)

        reps = REPS(np.zeros(10), 1.0, epsilon=0.7, seed=seed)
        for _ in range(20):
            X = reps.ask(50)
            assert abs(reps.tell(X, f(X)).kl - 0.7) < 1e-3
        assert -f(reps.mean) < 1e-2
        assert np.linalg.norm(reps.mean - opt) < 5e-2


def test_seeded_and_resumable() -> None:
    def run(reps: REPS, n: int) -> np.ndarray:
        for _ in range(n):
            X = reps.ask(20)
            reps.tell(X, -np.sum(X**2, axis=1))
        return reps.mean

    a = run(REPS(np.ones(5), 0.5, seed=7), 4)
    b = REPS(np.ones(5), 0.5, seed=7)
    run(b, 2)
    c = REPS.from_state_dict(json.loads(json.dumps(b.state_dict())))
    np.testing.assert_array_equal(run(c, 2), a)
    assert c.iteration == 4


def test_variance_floor_and_degenerate_returns() -> None:
    reps = REPS(np.zeros(4), 1.0, epsilon=1.0, min_std=[0.1, 0.2, 0.3, 0.4], seed=0)
    for _ in range(30):
        X = reps.ask(10)
        reps.tell(X, -np.sum(X**2, axis=1))
    np.testing.assert_array_equal(reps.std >= [0.1, 0.2, 0.3, 0.4], True)
    X = reps.ask(10)
    upd = reps.tell(X, np.full(10, 3.0))  # all equal: uniform weights, KL 0
    assert upd.kl == pytest.approx(0.0)
    np.testing.assert_allclose(reps.mean, X.mean(axis=0))
