"""The compiled arithmetic of the 1 kHz inner loop (numba, cached on disk).

The inner loop's maths is a few dozen operations on 6x7 and 7x7 matrices; in NumPy each costs
about a microsecond of call overhead, which alone would exceed the tick budget. These
functions do the same maths in one compiled call each. They hold no state and no policy:
:mod:`pbhw.control.kinematics`, :mod:`pbhw.control.osc` and :mod:`pbhw.control.safety` call them and own the
contracts. Shapes are fixed by the Franka: 7 joints, 6-D task.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from pbhw.samples import FloatArray


@njit(cache=True, inline="always")
def _mv(A: FloatArray, x: FloatArray) -> FloatArray:  # pragma: no cover - compiled
    """A @ x as a plain loop (numba's @ goes through BLAS, whose call costs more than the
    arithmetic at these sizes)."""
    n, m = A.shape
    out = np.zeros(n)
    for i in range(n):
        s = 0.0
        for k in range(m):
            s += A[i, k] * x[k]
        out[i] = s
    return out


@njit(cache=True, inline="always")
def _mtv(A: FloatArray, x: FloatArray) -> FloatArray:  # pragma: no cover - compiled
    """A.T @ x as a plain loop."""
    n, m = A.shape
    out = np.zeros(m)
    for k in range(n):
        xk = x[k]
        for i in range(m):
            out[i] += A[k, i] * xk
    return out


@njit(cache=True)
def symmetric_from_upper(A_upper: FloatArray) -> FloatArray:  # pragma: no cover - compiled
    """A copy of the square matrix with its lower triangle filled from its upper one."""
    n = A_upper.shape[0]
    out = A_upper.copy()
    for i in range(n):
        for j in range(i):
            out[i, j] = out[j, i]
    return out


@njit(cache=True)
def spd_inverse(A: FloatArray) -> FloatArray:  # pragma: no cover - compiled
    """The inverse of a symmetric positive-definite matrix by its Cholesky factor A = L L^T
    (a plain loop: for 6x6 / 7x7 it is several times cheaper than a LAPACK call through numba).
    Only the lower triangle of A is read. A matrix that is not positive definite gives NaN."""
    n = A.shape[0]
    L = np.zeros((n, n))
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return np.full((n, n), np.nan)
        L[j, j] = math.sqrt(s)
        for i in range(j + 1, n):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / L[j, j]
    # W = L^-1 (lower triangular), then A^-1 = W^T W.
    W = np.zeros((n, n))
    for i in range(n):
        W[i, i] = 1.0 / L[i, i]
        for j in range(i):
            s = 0.0
            for k in range(j, i):
                s -= L[i, k] * W[k, j]
            W[i, j] = s / L[i, i]
    out = np.empty((n, n))
    for i in range(n):
        for j in range(i + 1):
            s = 0.0
            for k in range(i, n):
                s += W[k, i] * W[k, j]
            out[i, j] = s
            out[j, i] = s
    return out


@njit(cache=True)
def task_space_inertia(J: FloatArray, Minv: FloatArray, damping: float) -> FloatArray:  # pragma: no cover
    """Lambda = (J M^-1 J^T + damping I)^-1, the operational-space inertia (6, 6)."""
    n, m = J.shape
    JMinv = np.zeros((n, m))
    for i in range(n):
        for k in range(m):
            s = 0.0
            for j in range(m):
                s += J[i, j] * Minv[j, k]
            JMinv[i, k] = s
    A = np.empty((n, n))
    for i in range(n):
        for j in range(i + 1):
            s = 0.0
            for k in range(m):
                s += JMinv[i, k] * J[j, k]
            A[i, j] = s
            A[j, i] = s
        A[i, i] += damping
    return spd_inverse(A)


@njit(cache=True)
def rotation_log(R: FloatArray) -> FloatArray:  # pragma: no cover - compiled
    """The rotation vector (3,) [rad] of a rotation matrix (the SO(3) logarithm)."""
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    c = min(1.0, max(-1.0, c))
    theta = math.acos(c)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < 1e-6:
        return 0.5 * v
    if math.pi - theta < 1e-4:
        # Near pi: axis from the diagonal of R = 2 a a^T - I, sign from the skew part.
        a = np.empty(3)
        for i in range(3):
            a[i] = math.sqrt(max(0.0, 0.5 * (R[i, i] + 1.0)))
        k = int(np.argmax(a))
        for i in range(3):
            if i != k:
                a[i] = math.copysign(a[i], R[k, i] + R[i, k])
        if v[k] < 0.0:
            a = -a
        return theta * a / np.linalg.norm(a)
    return (theta / (2.0 * math.sin(theta))) * v


@njit(cache=True)
def osc_torque(
    J: FloatArray,
    dJ_dq: FloatArray,
    Lambda: FloatArray,
    M: FloatArray,
    c: FloatArray,
    joint_damping: FloatArray,
    joint_coulomb: FloatArray,
    Minv: FloatArray,
    O_T_EE: FloatArray,
    R_ref: FloatArray,
    a_des: FloatArray,
    max_accel: float,
    q: FloatArray,
    dq: FloatArray,
    q_posture: FloatArray,
    gains: FloatArray,
) -> tuple[FloatArray, FloatArray]:  # pragma: no cover - compiled
    """The operational-space torque (7,) and the tracked acceleration (3,).

    a = a_des clipped to norm max_accel; xdd = [a; kp_rot log(R_ref R^T) - kd_rot w] with R
    the rotation of ``O_T_EE`` (4, 4);
    qdd0 = kp_q (q_posture - q) - kd_q dq; tau = J^T Lambda (xdd - Jdot dq - J qdd0)
    + M qdd0 + c + D dq + F_c tanh(v_ref / eps), with v_ref = dq + t_look qdd the joint
    velocity the command heads for (qdd = M^-1 (tau - c - D dq), the commanded joint
    acceleration): Coulomb friction is fed forward in the direction of the intended motion, so
    it is broken from rest too. ``gains`` = (kp_rot, kd_rot, kp_q, kd_q, t_look [s], eps [rad/s]).
    """
    a = a_des.copy()
    norm = math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
    if norm > max_accel:
        a *= max_accel / norm
    R_err = np.empty((3, 3))  # R_ref R^T, with R the rotation block of O_T_EE
    for i in range(3):
        for j in range(3):
            R_err[i, j] = R_ref[i, 0] * O_T_EE[j, 0] + R_ref[i, 1] * O_T_EE[j, 1] + R_ref[i, 2] * O_T_EE[j, 2]
    e_rot = rotation_log(R_err)
    Jdq = _mv(J, dq)
    qdd0 = gains[2] * (q_posture - q) - gains[3] * dq
    y = -(dJ_dq + _mv(J, qdd0))
    for i in range(3):
        y[i] += a[i]
        y[3 + i] += gains[0] * e_rot[i] - gains[1] * Jdq[3 + i]
    tau_task = _mtv(J, _mv(Lambda, y))
    qdd = _mv(Minv, tau_task) + qdd0
    tau = tau_task + _mv(M, qdd0) + c + joint_damping * dq
    for i in range(dq.shape[0]):
        tau[i] += joint_coulomb[i] * math.tanh((dq[i] + gains[4] * qdd[i]) / gains[5])
    return tau, a


@njit(cache=True)
def limit_torque(
    tau: FloatArray, tau_prev: FloatArray, tau_limit: FloatArray, rate: float
) -> tuple[FloatArray, bool, bool]:  # pragma: no cover - compiled
    """Clamp to +-tau_limit and to tau_prev +- rate; returns (torque, torque hit, rate hit)."""
    n = tau.shape[0]
    out = np.empty(n)
    torque_hit = False
    rate_hit = False
    for i in range(n):
        t = tau[i]
        if t > tau_limit[i]:
            t = tau_limit[i]
            torque_hit = True
        elif t < -tau_limit[i]:
            t = -tau_limit[i]
            torque_hit = True
        if t > tau_prev[i] + rate:
            t = tau_prev[i] + rate
            rate_hit = True
        elif t < tau_prev[i] - rate:
            t = tau_prev[i] - rate
            rate_hit = True
        out[i] = t
    return out, torque_hit, rate_hit


@njit(cache=True)
def outside(x: FloatArray, lo: FloatArray, hi: FloatArray) -> bool:  # pragma: no cover - compiled
    """Whether any x[i] is outside [lo[i], hi[i]] (NaN counts as outside)."""
    for i in range(x.shape[0]):  # noqa: SIM110 - a plain loop compiles; a generator does not
        if not (lo[i] <= x[i] <= hi[i]):
            return True
    return False


@njit(cache=True)
def all_finite(x: FloatArray) -> bool:  # pragma: no cover - compiled
    """Whether every entry of the 1-D array x is finite."""
    for i in range(x.shape[0]):  # noqa: SIM110 - a plain loop compiles; a generator does not
        if not math.isfinite(x[i]):
            return False
    return True


@njit(cache=True)
def state_outside(
    q: FloatArray, O_T_EE: FloatArray, dq: FloatArray, lo: FloatArray, hi: FloatArray
) -> bool:  # pragma: no cover - compiled
    """Whether the state leaves the nominal box: lo/hi stack the joint positions (7), the
    end-effector position (3, the translation of O_T_EE) and the joint velocities (7). NaN
    counts as outside."""
    n = q.shape[0]
    for i in range(n):
        if not (lo[i] <= q[i] <= hi[i]) or not (lo[n + 3 + i] <= dq[i] <= hi[n + 3 + i]):
            return True
    for i in range(3):  # noqa: SIM110 - a plain loop compiles; a generator does not
        if not (lo[n + i] <= O_T_EE[i, 3] <= hi[n + i]):
            return True
    return False


STATE_NOMINAL, STATE_OUTSIDE, STATE_NON_FINITE = 0, 1, 2
"""What :func:`state_check` finds."""


@njit(cache=True)
def state_check(
    time_s: float,
    q: FloatArray,
    dq: FloatArray,
    tau_J_d: FloatArray,
    tau_ext: FloatArray,
    O_T_EE: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
) -> int:  # pragma: no cover - compiled
    """The safety layer's one test of the state per tick: STATE_NON_FINITE if any entry of
    time, q, dq, tau_J_d, tau_ext (7 each) or O_T_EE (4, 4) is NaN/Inf; else STATE_OUTSIDE if
    it leaves the nominal box (lo/hi as in :func:`state_outside`); else STATE_NOMINAL."""
    if not math.isfinite(time_s):
        return STATE_NON_FINITE
    for i in range(q.shape[0]):
        if not (
            math.isfinite(q[i]) and math.isfinite(dq[i]) and math.isfinite(tau_J_d[i]) and math.isfinite(tau_ext[i])
        ):
            return STATE_NON_FINITE
    for i in range(4):
        for j in range(4):
            if not math.isfinite(O_T_EE[i, j]):
                return STATE_NON_FINITE
    return STATE_OUTSIDE if state_outside(q, O_T_EE, dq, lo, hi) else STATE_NOMINAL


@njit(cache=True)
def pd_acceleration(
    target_m: FloatArray, O_T_EE: FloatArray, J: FloatArray, dq: FloatArray, kp_per_s2: float, kd_per_s: float
) -> FloatArray:  # pragma: no cover - compiled
    """kp (target - p) - kd v, with p the translation of O_T_EE and v = J[:3] dq: a Cartesian
    PD acceleration towards ``target_m`` [m/s^2]."""
    v = _mv(J[:3], dq)
    out = np.empty(3)
    for i in range(3):
        out[i] = kp_per_s2 * (target_m[i] - O_T_EE[i, 3]) - kd_per_s * v[i]
    return out


@njit(cache=True)
def consistent_force(
    Lambda: FloatArray, J: FloatArray, Minv: FloatArray, tau_ext: FloatArray
) -> FloatArray:  # pragma: no cover - compiled
    """The force part (3,) of F = Lambda J M^-1 tau_ext, the dynamically consistent inverse of
    tau_ext = J^T F."""
    return _mv(Lambda, _mv(J, _mv(Minv, tau_ext)))[:3]


@njit(cache=True)
def dynamics_terms(
    M_upper: FloatArray, J: FloatArray, dJ: FloatArray, dq: FloatArray, nle: FloatArray, g: FloatArray, damping: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:  # pragma: no cover - compiled
    """(M, M^-1, Lambda, c, J_dot dq, g) from Pinocchio's upper-triangular M, the end-effector
    Jacobian and its time variation, the joint velocities, the nonlinear effects and gravity:
    c = nle - g. All outputs are fresh arrays (Pinocchio's buffers are reused every call)."""
    M = symmetric_from_upper(M_upper)
    Minv = spd_inverse(M)
    return M, Minv, task_space_inertia(J, Minv, damping), nle - g, _mv(dJ, dq), g.copy()


@njit(cache=True)
def torque_command_violation(
    tau: FloatArray, tau_prev: FloatArray, rate_max: float, tau_max: FloatArray
) -> int:  # pragma: no cover - compiled
    """The first joint breaking the torque contract, encoded: -1 none, j (0..6) a rate
    violation at joint j, 100 + j a torque-limit violation at joint j; NaN/Inf is 200 + j."""
    n = tau.shape[0]
    for j in range(n):
        if not math.isfinite(tau[j]):
            return 200 + j
    for j in range(n):
        if abs(tau[j] - tau_prev[j]) > rate_max:
            return j
    for j in range(n):
        if abs(tau[j]) > tau_max[j]:
            return 100 + j
    return -1
