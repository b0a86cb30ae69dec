"""Contact-force estimation f_c from the external joint torques.

The robot's external-torque estimate satisfies tau_ext = J^T F_ext, with F_ext the wrench the
environment applies at the end-effector (base frame; force [N] then moment [Nm]). It is
inverted with a damped pseudo-inverse of J^T; the force part is filtered with a Kalman filter
(filterpy, random-walk force model), which is a tuned first-order low-pass with a known
noise model.
"""

from __future__ import annotations

import numpy as np

from pbhw.errors import InvalidArgumentError
from pbhw.samples import FloatArray


def wrench_from_joint_torques(J: FloatArray, tau_ext_Nm: FloatArray, damping: float = 1e-3) -> FloatArray:
    """F = (J J^T + damping^2 I)^-1 J tau_ext: the least-squares wrench (6,) at the frame of
    ``J`` (6, 7) explaining the external joint torques, damped near singularities."""
    JJt = J @ J.T
    JJt[np.diag_indices(6)] += damping * damping
    return np.asarray(np.linalg.solve(JJt, J @ tau_ext_Nm), dtype=float)


class ContactForceEstimator:
    """f_c in [N], base frame, from the external joint torques, Kalman-filtered.

    Args:
        period_s: Update period in [s] (the force-feature rate: 10 ms in sim, 33 ms on the bench).
        measurement_std_N: Noise of one raw estimate in [N].
        process_std_N_per_sqrt_s: How fast the true force may wander, in [N/sqrt(s)].
        damping: Damping of the pseudo-inverse.
    """

    def __init__(
        self,
        period_s: float,
        measurement_std_N: float = 0.5,
        process_std_N_per_sqrt_s: float = 20.0,
        damping: float = 1e-3,
    ) -> None:
        if period_s <= 0:
            raise InvalidArgumentError(f"period_s must be > 0, got {period_s}")
        self.damping = damping
        # Imported here: filterpy pulls in scipy.stats, slow to import, which the safety layer,
        # a user of wrench_from_joint_torques above, does not need.
        from filterpy.kalman import KalmanFilter

        kf = KalmanFilter(dim_x=3, dim_z=3)
        kf.F = np.eye(3)
        kf.H = np.eye(3)
        kf.Q = np.eye(3) * process_std_N_per_sqrt_s**2 * period_s
        kf.R = np.eye(3) * measurement_std_N**2
        kf.P = np.eye(3) * 100.0
        kf.x = np.zeros((3, 1))
        self._kf = kf

    def reset(self) -> None:
        self._kf.x = np.zeros((3, 1))
        self._kf.P = np.eye(3) * 100.0

    def update(self, J: FloatArray, tau_ext_Nm: FloatArray) -> FloatArray:
        """Feed one external-torque reading; returns the filtered force f_c (3,) in [N]."""
        raw = wrench_from_joint_torques(J, tau_ext_Nm, self.damping)[:3]
        self._kf.predict()
        self._kf.update(raw.reshape(3, 1))
        return self.force_N

    @property
    def force_N(self) -> FloatArray:
        return np.asarray(self._kf.x, dtype=float).reshape(3).copy()
