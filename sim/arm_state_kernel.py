"""The compiled arithmetic of the mock arm's ``read_state`` (numba, cached on disk).

Per control tick the mock checks the robot's limits, filters the external-torque estimate,
adds sensor noise and assembles the state; in NumPy that is some twenty small-array calls, a
microsecond of overhead each. Here it is two compiled calls. They hold no state of their own:
:class:`~pbhw.sim.mock_arm.MockArm` owns the contract and the errors.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from pbhw.samples import FloatArray

STATE_VALUES = 51
"""Length of the flat state buffer: q, dq, tau_J, tau_J_d, tau_ext_hat_filtered (7 each), then
O_T_EE (4 x 4, row-major)."""


@njit(cache=True)
def limits_exceeded(
    q: FloatArray,
    dq: FloatArray,
    tau_ext: FloatArray,
    force_N: float,
    q_lo: FloatArray,
    q_hi: FloatArray,
    dq_max: FloatArray,
    torque_threshold: FloatArray,
    force_threshold_N: float,
) -> bool:  # pragma: no cover - compiled
    """Whether any joint is outside [q_lo, q_hi], faster than dq_max or beyond its collision
    torque threshold, or the contact force is beyond its threshold (NaN counts as beyond)."""
    for j in range(q.shape[0]):
        if not (q_lo[j] <= q[j] <= q_hi[j]) or not (abs(dq[j]) <= dq_max[j]):
            return True
        if not (abs(tau_ext[j]) <= torque_threshold[j]):
            return True
    return not (force_N <= force_threshold_N)


@njit(cache=True)
def assemble_state(
    q: FloatArray,
    dq: FloatArray,
    gravity_Nm: FloatArray,
    ee_pos_m: FloatArray,
    ee_xmat: FloatArray,
    tau_cmd_Nm: FloatArray,
    tau_ext_Nm: FloatArray,
    noise: FloatArray,
    ext_alpha: float,
    tau_ext_filtered: FloatArray,
    out: FloatArray,
) -> None:  # pragma: no cover - compiled
    """Fill ``out`` (:data:`STATE_VALUES`) with the measured state and update
    ``tau_ext_filtered`` in place (first-order low-pass of gain ``ext_alpha``).

    ``noise`` (21,) is the tick's sensor noise: q, tau_J, tau_ext. Measured q = q + noise;
    tau_J = command + gravity + noise; tau_ext_hat_filtered low-passes tau_ext + noise; dq and
    tau_J_d are exact; O_T_EE from the end-effector site's position (3,) and rotation (9,).
    """
    n = q.shape[0]
    for j in range(n):
        tau_ext_filtered[j] += ext_alpha * (tau_ext_Nm[j] + noise[2 * n + j] - tau_ext_filtered[j])
        out[j] = q[j] + noise[j]
        out[n + j] = dq[j]
        out[2 * n + j] = tau_cmd_Nm[j] + gravity_Nm[j] + noise[n + j]
        out[3 * n + j] = tau_cmd_Nm[j]
        out[4 * n + j] = tau_ext_filtered[j]
    T = 5 * n
    for r in range(3):
        for c in range(3):
            out[T + 4 * r + c] = ee_xmat[3 * r + c]
        out[T + 4 * r + 3] = ee_pos_m[r]
    out[T + 12] = 0.0
    out[T + 13] = 0.0
    out[T + 14] = 0.0
    out[T + 15] = 1.0


@njit(cache=True)
def arm_contacts(geom: np.ndarray, geom_bodyid: np.ndarray, on_arm: np.ndarray) -> np.ndarray:  # pragma: no cover
    """Indices of the contacts (``geom``: (ncon, 2) geom pairs) between an arm body and anything
    else (``on_arm``: per body)."""
    out = np.empty(geom.shape[0], dtype=np.int64)
    k = 0
    for i in range(geom.shape[0]):
        if on_arm[geom_bodyid[geom[i, 0]]] != on_arm[geom_bodyid[geom[i, 1]]]:
            out[k] = i
            k += 1
    return out[:k]
