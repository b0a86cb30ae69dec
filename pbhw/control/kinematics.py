"""Kinematics and dynamics of the arm from Pinocchio, loaded from the simulator's own MJCF.

All Jacobians are in Pinocchio's ``LOCAL_WORLD_ALIGNED`` convention: rows 0-2 the linear
velocity of the frame origin in the base frame, rows 3-5 the angular velocity in the base
frame. The mass matrix includes the joints' armature (reflected rotor inertia), as MuJoCo's
does. Gravity is computed but the torque controllers leave it out: the robot adds it.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from pbhw.control.osc_kernel import dynamics_terms, symmetric_from_upper
from pbhw.errors import PbhwError
from pbhw.franka_constants import DOF, EE_SITE, Q_MAX_RAD, Q_MIN_RAD, Q_READY_RAD
from pbhw.samples import FloatArray

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


class ArmDynamics(NamedTuple):
    """Everything a torque controller needs at one state (a NamedTuple: built every tick).

    Attributes:
        q, dq: The joint state it was computed at, [rad], [rad/s], (7,).
        O_T_EE: End-effector pose in the base frame (4, 4).
        J: End-effector Jacobian (6, 7), LOCAL_WORLD_ALIGNED.
        dJ_dq: J_dot @ dq (6,), the classical acceleration of the EE at zero joint acceleration.
        M: Joint-space mass matrix (7, 7), symmetric, with armature.
        Minv: Its inverse (7, 7).
        Lambda: Operational-space inertia (J M^-1 J^T + damping I)^-1 (6, 6), damped near
            singularities by the kinematics' ``task_damping``.
        c: Coriolis and centrifugal torques C(q, dq) @ dq in [Nm], (7,).
        g: Gravity torques in [Nm], (7,).
    """

    q: FloatArray
    dq: FloatArray
    O_T_EE: FloatArray
    J: FloatArray
    dJ_dq: FloatArray
    M: FloatArray
    Minv: FloatArray
    Lambda: FloatArray
    c: FloatArray
    g: FloatArray


class ArmKinematics:
    """Pinocchio model of the arm built from its MJCF file (``buildModelFromMJCF``)."""

    def __init__(self, mjcf_path: str | Path, ee_frame: str = EE_SITE, task_damping: float = 1e-3) -> None:
        self.model = pin.buildModelFromMJCF(str(mjcf_path))
        if self.model.nv != DOF:
            raise PbhwError(f"{mjcf_path}: expected a {DOF}-DoF arm, Pinocchio found nv={self.model.nv}")
        self.data = self.model.createData()
        if not self.model.existFrame(ee_frame):
            names = [f.name for f in self.model.frames]
            raise PbhwError(f"frame {ee_frame!r} not in {mjcf_path}; available frames: {names}")
        self.ee_frame = ee_frame
        self.ee_id = self.model.getFrameId(ee_frame)
        self.damping = np.array(self.model.damping, dtype=float)
        self.friction = np.array(self.model.friction, dtype=float)
        """Coulomb friction per joint [Nm] (the model file's ``frictionloss``)."""
        self.task_damping = task_damping

    def frame_id(self, name: str) -> int:
        if not self.model.existFrame(name):
            names = [f.name for f in self.model.frames]
            raise PbhwError(f"unknown frame {name!r}; available frames: {names}")
        return int(self.model.getFrameId(name))

    def pose(self, q: FloatArray, frame: str | None = None) -> FloatArray:
        """Pose of ``frame`` (default: the end-effector) in the base frame (4, 4)."""
        fid = self.ee_id if frame is None else self.frame_id(frame)
        pin.forwardKinematics(self.model, self.data, q)
        return np.array(pin.updateFramePlacement(self.model, self.data, fid).homogeneous)

    def jacobian(self, q: FloatArray, frame: str | None = None) -> FloatArray:
        """Jacobian (6, 7) of ``frame`` (default: the end-effector), LOCAL_WORLD_ALIGNED."""
        fid = self.ee_id if frame is None else self.frame_id(frame)
        return np.array(pin.computeFrameJacobian(self.model, self.data, q, fid, _LWA))

    def mass_matrix(self, q: FloatArray) -> FloatArray:
        """Joint-space mass matrix (7, 7), symmetric, with armature."""
        return symmetric_from_upper(pin.crba(self.model, self.data, q))

    def gravity(self, q: FloatArray) -> FloatArray:
        """Gravity torques g(q) in [Nm], (7,)."""
        return np.array(pin.computeGeneralizedGravity(self.model, self.data, q))

    def coriolis(self, q: FloatArray, dq: FloatArray) -> FloatArray:
        """Coriolis and centrifugal torques C(q, dq) dq in [Nm], (7,)."""
        return np.array(pin.nonLinearEffects(self.model, self.data, q, dq)) - self.gravity(q)

    def compute(self, q: FloatArray, dq: FloatArray) -> ArmDynamics:
        """All terms at (q, dq) in one pass (the controller's per-tick call)."""
        model, data = self.model, self.data
        # M (upper), nle, g, joint Jacobians and their time variation, kinematics.
        pin.computeAllTerms(model, data, q, dq)
        oMf = pin.updateFramePlacement(model, data, self.ee_id)
        J = pin.getFrameJacobian(model, data, self.ee_id, _LWA)
        # d/dt(J_LWA) dq is the frame's classical acceleration at zero joint acceleration.
        dJ = pin.getFrameJacobianTimeVariation(model, data, self.ee_id, _LWA)
        M, Minv, Lambda, c, dJ_dq, g = dynamics_terms(data.M, J, dJ, dq, data.nle, data.g, self.task_damping)
        return ArmDynamics(
            q=q, dq=dq, O_T_EE=oMf.homogeneous, J=J, dJ_dq=dJ_dq, M=M, Minv=Minv, Lambda=Lambda, c=c, g=g
        )

    def inverse_kinematics(
        self,
        p_target_m: FloatArray,
        R_target: FloatArray,
        q_seed: FloatArray | None = None,
        *,
        q_posture: FloatArray | None = None,
        tol_m: float = 1e-7,
        tol_rad: float = 1e-7,
        max_iters: int = 300,
    ) -> FloatArray:
        """Joint positions putting the end-effector at ``p_target_m`` with orientation
        ``R_target``: damped least squares (Gauss-Newton on the world-frame pose error),
        posture in the null space, joint limits respected.

        ``q_seed`` is where the solver starts (default: Franka's ready pose
        ``Q_READY_RAD``). A seed at or near a singularity (e.g. the stretched arm q = 0, whose
        elbow sits on its joint-4 limit) can trap the solver against the joint limits; if the
        solve from ``q_seed`` fails it is retried from ``Q_READY_RAD``. ``q_posture`` is the
        null-space target (default: the seed of the attempt). Converged means position error
        below ``tol_m`` [m] and rotation error (angle of R_target R^T) below ``tol_rad``
        [rad]. Raises PbhwError if no attempt converges."""
        target = pin.SE3(np.asarray(R_target, dtype=float), np.asarray(p_target_m, dtype=float))
        seeds = [Q_READY_RAD] if q_seed is None else [np.asarray(q_seed, dtype=float), Q_READY_RAD]
        err = np.full(6, np.inf)
        for seed in seeds:
            q, err = self._ik_attempt(target, seed, q_posture, tol_m, tol_rad, max_iters)
            if q is not None:
                return q
        raise PbhwError(
            f"inverse kinematics did not converge to {np.round(p_target_m, 4).tolist()} "
            f"(position error {np.linalg.norm(err[:3]) * 1e3:.2f} mm, rotation error "
            f"{np.linalg.norm(err[3:]):.2e} rad); is the target reachable?"
        )

    def _ik_attempt(
        self,
        target: pin.SE3,
        seed: FloatArray,
        q_posture: FloatArray | None,
        tol_m: float,
        tol_rad: float,
        max_iters: int,
    ) -> tuple[FloatArray | None, FloatArray]:
        """One damped-least-squares solve from ``seed``: (q or None, last pose error)."""
        lo, hi = Q_MIN_RAD + 1e-3, Q_MAX_RAD - 1e-3
        q = np.clip(np.array(seed, dtype=float), lo, hi)
        posture = q.copy() if q_posture is None else np.asarray(q_posture, dtype=float)
        err = np.full(6, np.inf)
        for _ in range(max_iters):
            pin.forwardKinematics(self.model, self.data, q)
            current = pin.updateFramePlacement(self.model, self.data, self.ee_id)
            err = np.concatenate(
                (target.translation - current.translation, pin.log3(target.rotation @ current.rotation.T))
            )
            if np.linalg.norm(err[:3]) < tol_m and np.linalg.norm(err[3:]) < tol_rad:
                return q, err
            J = pin.computeFrameJacobian(self.model, self.data, q, self.ee_id, _LWA)
            # Task step: damped least squares (bounded near singularities).
            step = J.T @ np.linalg.solve(J @ J.T + 1e-6 * np.eye(6), err)
            # Posture step through an exact null-space projector (undamped pseudo-inverse):
            # with the damped one, J N != 0 and the posture pull leaks into the pose error,
            # stalling convergence at ~1e-7.
            N = np.eye(DOF) - np.linalg.pinv(J, rcond=1e-6) @ J
            step += N @ (0.1 * (posture - q))
            q = np.clip(q + np.clip(step, -0.2, 0.2), lo, hi)
        return None, err
