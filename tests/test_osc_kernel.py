"""The compiled inner-loop kernels against independent references (Pinocchio, NumPy)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from pbhw.osc_kernel import limit_torque, outside, rotation_log, symmetric_from_upper, task_space_inertia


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
