"""Operational-space control: a desired 3-D end-effector acceleration to joint torques.

The action of the policies is the end-effector's linear acceleration a_des in [m/s^2]
(base frame). The controller tracks it while holding the end-effector orientation at a
reference R_ref, with a posture task in the null space:

    xdd_task = [a_des; Kp_o log(R_ref R^T) - Kd_o w] - Jdot dq
    Lambda   = (J M^-1 J^T + lambda I)^-1   (ArmDynamics.Lambda)
    tau      = J^T Lambda xdd_task + (M - J^T Lambda J) qdd_posture + C dq + D dq

with qdd_posture = Kp_q (q_posture - q) - Kd_q dq. (M - J^T Lambda J) = M N is the posture
acceleration projected into the dynamically consistent null space. Gravity is not in tau:
the robot adds it (libfranka's torque contract). D dq compensates the model's joint damping.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike

from pbhw.errors import InvalidCommandError
from pbhw.kinematics import ArmDynamics, ArmKinematics
from pbhw.rig_config import ControlConfig
from pbhw.samples import FloatArray, RobotState


@dataclass(frozen=True, slots=True)
class OscCommand:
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

    def hold_orientation(self, R_ref: ArrayLike) -> None:
        """Set the end-effector orientation to hold (rotation matrix, base frame)."""
        self.R_ref = np.array(R_ref, dtype=float)

    def compute(self, state: RobotState, a_des_m_s2: ArrayLike, dynamics: ArmDynamics | None = None) -> OscCommand:
        """Torques (7,) tracking ``a_des_m_s2`` (3,) at ``state``; ``dynamics`` are the
        model terms at that state if the caller already computed them."""
        a_des = np.asarray(a_des_m_s2, dtype=float)
        if a_des.shape != (3,) or not np.isfinite(a_des).all():
            raise InvalidCommandError(f"desired acceleration must be 3 finite values, got {a_des!r}")
        cfg = self.config
        norm = math.sqrt(a_des @ a_des)
        if norm > cfg.max_accel_m_s2:
            a_des = a_des * (cfg.max_accel_m_s2 / norm)
        dyn = dynamics if dynamics is not None else self.kin.compute(state.q, state.dq)
        R = dyn.O_T_EE[:3, :3]
        if self.R_ref is None:
            self.R_ref = R.copy()
        J, dq = dyn.J, state.dq
        e_rot = pin.log3(self.R_ref @ R.T)
        alpha = cfg.orientation_kp_per_s2 * e_rot - cfg.orientation_kd_per_s * (J[3:] @ dq)
        qdd_posture = cfg.nullspace_kp_per_s2 * (self.q_posture - state.q) - cfg.nullspace_kd_per_s * dq
        # Task-space acceleration left for the task after the posture's share: the posture
        # acceleration then acts only in the null space (M - J^T Lambda J) qdd_posture.
        y = np.concatenate((a_des, alpha)) - dyn.dJ_dq - J @ qdd_posture
        tau = J.T @ (dyn.Lambda @ y) + dyn.M @ qdd_posture + dyn.c + self.kin.damping * dq
        return OscCommand(tau_Nm=tau, a_cmd_m_s2=a_des, dynamics=dyn)


def reach_acceleration(
    p_m: FloatArray, v_m_s: FloatArray, target_m: FloatArray, kp_per_s2: float, kd_per_s: float
) -> FloatArray:
    """A critically damped PD acceleration towards ``target_m`` (the demo's 'policy')."""
    return kp_per_s2 * (np.asarray(target_m) - p_m) - kd_per_s * v_m_s
