"""The safety layer's nominal tick in one compiled call (numba, cached on disk).

Nearly every tick of a trial needs no intervention: the state is finite and inside the soft
limits, the command is finite, the contact force below its limit, and the command within the
torque and rate limits. :func:`nominal_tick` decides that and computes what the layer would
return, in one call; :class:`~pbhw.control.safety.SafetyLayer` takes its full path (every
check in order, with its counters, events and messages) whenever the answer is no, so this
function can only ever agree with it.
"""

from __future__ import annotations

import math

from numba import njit

from pbhw.control.osc_kernel import STATE_NOMINAL, consistent_force, state_check
from pbhw.samples import FloatArray


@njit(cache=True)
def nominal_tick(
    time_s: float,
    q: FloatArray,
    dq: FloatArray,
    tau_J_d: FloatArray,
    tau_ext: FloatArray,
    O_T_EE: FloatArray,
    nominal_lo: FloatArray,
    nominal_hi: FloatArray,
    tau_Nm: FloatArray,
    Lambda: FloatArray,
    J: FloatArray,
    Minv: FloatArray,
    tau_limit: FloatArray,
    rate_Nm_per_tick: float,
    force_limit_N: float,
    force_out: FloatArray,
) -> bool:  # pragma: no cover - compiled
    """Whether the tick is nominal; if so ``force_out`` (3,) holds the contact-force estimate
    F = (Lambda J M^-1 tau_ext)[:3] [N] and ``tau_Nm`` (7,) passes unchanged.

    Nominal: the state finite and inside the nominal box (:func:`state_check`), ``tau_Nm``
    finite, within +-``tau_limit`` and within ``rate_Nm_per_tick`` of ``tau_J_d`` (the very
    comparisons of :func:`~pbhw.control.osc_kernel.limit_torque`), and |F| finite and below
    ``force_limit_N`` by more than rounding (a force at the limit takes the full path).
    """
    if state_check(time_s, q, dq, tau_J_d, tau_ext, O_T_EE, nominal_lo, nominal_hi) != STATE_NOMINAL:
        return False
    n = q.shape[0]
    for i in range(n):
        t = tau_Nm[i]
        if not math.isfinite(t) or t > tau_limit[i] or t < -tau_limit[i]:
            return False
        if t > tau_J_d[i] + rate_Nm_per_tick or t < tau_J_d[i] - rate_Nm_per_tick:
            return False
    # The full path's own estimate (the same arithmetic, so the same force).
    f = consistent_force(Lambda, J, Minv, tau_ext)
    f2 = 0.0
    for i in range(3):
        force_out[i] = f[i]
        f2 += f[i] * f[i]
    margin = force_limit_N * (1.0 - 1e-9)
    return f2 <= margin * margin
