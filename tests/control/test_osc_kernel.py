"""The compiled inner-loop kernels against independent references (Pinocchio, NumPy)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from pbhw.control.osc_kernel import (
    all_finite,
    limit_torque,
    outside,
    pd_acceleration,
    rotation_log,
    spd_inverse,
    state_outside,
    symmetric_from_upper,
    task_space_inertia,
)


def test_rotation_log_matches_pinocchio() -> None:
    """Random rotations, the identity, tiny angles and angles near pi."""
    rng = np.random.default_rng(0)
    axes = rng.normal(size=(300, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate((rng.uniform(0, np.pi, 280), [0.0, 1e-8, 1e-5, np.pi - 1e-6, np.pi - 1e-3] * 4))
    for axis, angle in zip(axes, angles, strict=True):
        R = pin.exp3(axis * angle)
        np.testing.assert_allclose(rotation_log(R), pin.log3(R), atol=1e-6)


def test_limit_torque_matches_a_numpy_reference() -> None:
    rng = np.random.default_rng(1)
    limit = np.array([87.0] * 4 + [12.0] * 3)
    for _ in range(500):
        tau, prev = rng.normal(0, 40, 7), rng.normal(0, 10, 7)
        out, torque_hit, rate_hit = limit_torque(tau, prev, limit, 0.99)
        clamped = np.clip(tau, -limit, limit)
        expected = np.clip(clamped, prev - 0.99, prev + 0.99)
        np.testing.assert_array_equal(out, expected)
        assert torque_hit == bool(np.any(clamped != tau))
        assert rate_hit == bool(np.any(expected != clamped))


def test_linear_algebra_kernels() -> None:
    rng = np.random.default_rng(2)
    A = rng.normal(size=(7, 7))
    M = A @ A.T + 7 * np.eye(7)
    np.testing.assert_array_equal(symmetric_from_upper(np.triu(M)), M)
    J = rng.normal(size=(6, 7))
    Minv = np.linalg.inv(M)
    np.testing.assert_allclose(task_space_inertia(J, Minv, 1e-3), np.linalg.inv(J @ Minv @ J.T + 1e-3 * np.eye(6)))
    lo, hi = np.zeros(3), np.ones(3)
    assert not outside(np.array([0.5, 0.0, 1.0]), lo, hi)
    assert outside(np.array([0.5, -1e-9, 0.5]), lo, hi)
    assert outside(np.array([np.nan, 0.5, 0.5]), lo, hi)


def test_spd_inverse_matches_numpy_and_refuses_indefinite_matrices() -> None:
    """Well and badly conditioned SPD matrices of the tick's sizes; an indefinite one is NaN."""
    rng = np.random.default_rng(3)
    for n in (6, 7):
        for scale in (1e-4, 1.0, 1e3):
            A = rng.normal(size=(n, n))
            S = scale * (A @ A.T + 1e-3 * np.eye(n))
            inv = spd_inverse(S)
            np.testing.assert_allclose(inv, np.linalg.inv(S), rtol=1e-7, atol=1e-9 * np.abs(np.linalg.inv(S)).max())
            np.testing.assert_array_equal(inv, inv.T)
    assert np.isnan(spd_inverse(np.diag([1.0, -1.0, 1.0]))).all()


def test_state_checks_match_numpy_references() -> None:
    """The safety layer's nominal-path checks against plain NumPy, including NaN anywhere."""
    rng = np.random.default_rng(4)
    lo, hi = -np.ones(17), np.ones(17)
    for _ in range(500):
        q, p, dq = rng.uniform(-1.2, 1.2, 7), rng.uniform(-1.2, 1.2, 3), rng.uniform(-1.2, 1.2, 7)
        if rng.random() < 0.1:
            (q, p, dq)[rng.integers(3)][0] = np.nan
        T = np.eye(4)
        T[:3, 3] = p
        x = np.concatenate((q, p, dq))
        assert state_outside(q, T, dq, lo, hi) == (not np.all((lo <= x) & (x <= hi)))
        assert all_finite(x) == bool(np.isfinite(x).all())
    assert state_outside(np.zeros(7), np.eye(4), np.zeros(7), lo, hi) is False


def test_pd_acceleration_matches_numpy() -> None:
    rng = np.random.default_rng(5)
    J, dq, T = rng.normal(size=(6, 7)), rng.normal(size=7), np.eye(4)
    T[:3, 3] = rng.normal(size=3)
    target = rng.normal(size=3)
    expected = 100.0 * (target - T[:3, 3]) - 20.0 * (J[:3] @ dq)
    np.testing.assert_allclose(pd_acceleration(target, T, J, dq, 100.0, 20.0), expected, rtol=1e-12)
