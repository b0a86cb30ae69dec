"""Operational-space control: a desired 3-D end-effector acceleration to joint torques.

The action of the policies is the end-effector's linear acceleration a_des in [m/s^2]
(base frame). The controller tracks it while holding the end-effector orientation at a
reference R_ref, with a posture task in the null space:

    xdd_task = [a_des; Kp_o log(R_ref R^T) - Kd_o w] - Jdot dq
    Lambda   = (J M^-1 J^T + lambda I)^-1   (ArmDynamics.Lambda)
    tau      = J^T Lambda xdd_task + (M - J^T Lambda J) qdd_posture + C dq + D dq
               + F_c tanh((dq + t_look qdd) / eps)

with qdd_posture = Kp_q (q_posture - q) - Kd_q dq. (M - J^T Lambda J) = M N is the posture
acceleration projected into the dynamically consistent null space. Gravity is not in tau:
the robot adds it (libfranka's torque contract). D dq compensates the model's joint damping
and the last term its Coulomb friction F_c (both from the arm's model file, the friction left
after Franka's joint-torque loop), fed forward towards the velocity the command heads for
(qdd the commanded joint acceleration), so that it is also broken from rest. Without it a
commanded 0.3 m/s² stalled the finger 1–2 cm short of a DMP's goal (the primitive's spring
is soft: α_z β_z τ² ≈ 17 /s² for adjust), which put presses on the cap's lid instead of its tab.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from pbhw.control.kinematics import ArmDynamics, ArmKinematics
from pbhw.control.osc_kernel import all_finite, osc_torque
from pbhw.errors import InvalidCommandError
from pbhw.rig_config import ControlConfig
from pbhw.samples import FloatArray, RobotState


class OscCommand(NamedTuple):
    """One controller output.

    Attributes:
        tau_Nm: Joint torques (7,) excluding gravity, before the safety layer.
        a_cmd_m_s2: The linear acceleration actually tracked (after clipping), (3,).
        dynamics: The model terms it was computed from (reusable by the safety layer).
    """

    tau_Nm: FloatArray
    a_cmd_m_s2: FloatArray
    dynamics: ArmDynamics


class CartesianAccelerationController:
    """Tracks a desired end-effector acceleration with the orientation held fixed."""

    def __init__(
        self,
        kinematics: ArmKinematics,
        config: ControlConfig,
        q_posture_rad: ArrayLike,
        R_ref: ArrayLike | None = None,
    ) -> None:
        self.kin = kinematics
        self.config = config
        self.q_posture = np.array(q_posture_rad, dtype=float)
        self.R_ref: FloatArray | None = None if R_ref is None else np.array(R_ref, dtype=float)
        self._gains = np.array(
            [
                config.orientation_kp_per_s2,
                config.orientation_kd_per_s,
                config.nullspace_kp_per_s2,
                config.nullspace_kd_per_s,
                config.friction_lookahead_s,
                config.friction_velocity_eps_rad_s,
            ]
        )
        self.joint_coulomb = config.coulomb_compensation * np.asarray(kinematics.friction, dtype=float)

    def hold_orientation(self, R_ref: ArrayLike) -> None:
        """Set the end-effector orientation to hold (rotation matrix, base frame)."""
        self.R_ref = np.array(R_ref, dtype=float)

    def compute(self, state: RobotState, a_des_m_s2: ArrayLike, dynamics: ArmDynamics | None = None) -> OscCommand:
        """Torques (7,) tracking ``a_des_m_s2`` (3,) at ``state``; ``dynamics`` are the
        model terms at that state if the caller already computed them."""
        a_des = np.asarray(a_des_m_s2, dtype=float)
        if a_des.shape != (3,) or not all_finite(a_des):
            raise InvalidCommandError(f"desired acceleration must be 3 finite values, got {a_des!r}")
        cfg = self.config
        dyn = dynamics if dynamics is not None else self.kin.compute(state.q, state.dq)
        R = dyn.O_T_EE[:3, :3]
        if self.R_ref is None:
            self.R_ref = R.copy()
        tau, a_cmd = osc_torque(
            dyn.J, dyn.dJ_dq, dyn.Lambda, dyn.M, dyn.c, self.kin.damping, self.joint_coulomb, dyn.Minv,
            dyn.O_T_EE, self.R_ref, a_des, cfg.max_accel_m_s2, state.q, state.dq, self.q_posture, self._gains,
        )  # fmt: skip
        return OscCommand(tau_Nm=tau, a_cmd_m_s2=a_cmd, dynamics=dyn)


def reach_acceleration(
    p_m: FloatArray, v_m_s: FloatArray, target_m: FloatArray, kp_per_s2: float, kd_per_s: float
) -> FloatArray:
    """A critically damped PD acceleration towards ``target_m`` (the demo's 'policy')."""
    return kp_per_s2 * (np.asarray(target_m) - p_m) - kd_per_s * v_m_s
