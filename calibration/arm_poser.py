"""Moving the arm to calibration poses and capturing a frame there, on the sim and the bench rig.

A calibration view needs the arm at rest at a chosen end-effector pose, one camera frame
exposed there and the joint positions at that exposure. :class:`ArmPoser` does that through
the same path as every other motion in pbhw: a minimum-jerk Cartesian path for the position
and a geodesic (constant-axis) path for the orientation on the same profile, tracked by the
operational-space controller with the null-space posture moved along the same profile to the
pose's inverse-kinematics solution (seeded at the current joints), every
torque through the one safety layer. A pose that inverse kinematics cannot reach within the
joint soft limits is refused before the arm moves (:meth:`ArmPoser.plan`).

Times are the rig clock's: a frame's ``time`` (exposure) is matched to the joint positions
logged closest to it.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from pbhw.control.osc import CartesianAccelerationController
from pbhw.control.realtime import realtime_loop
from pbhw.control.safety import SafetyLayer
from pbhw.control.trajectory import min_jerk
from pbhw.errors import CalibrationError, PbhwError
from pbhw.franka_constants import FLANGE_SITE, Q_MAX_RAD, Q_MIN_RAD, Q_READY_RAD
from pbhw.interfaces import RgbCamera
from pbhw.rig import Rig
from pbhw.samples import FloatArray, ImageSample, RobotState

EXTRA_JOINT_MARGIN_RAD = 0.05
"""A planned pose keeps this much more than the safety layer's soft zone from every joint limit."""

MAX_POSTURE_DEVIATION_RAD = 1.4
"""A planned pose's joints 1-6 stay within this of the home posture (a solution on another
configuration branch would swing the arm through it; joint 7 only rolls the flange)."""


@dataclass(frozen=True)
class PlannedPose:
    """An end-effector pose the arm can reach.

    Attributes:
        T_base_ee: Target end-effector pose in the base frame (4, 4), [m].
        q_rad: Its inverse-kinematics solution (7,), [rad] (the controller's posture target).
    """

    T_base_ee: FloatArray
    q_rad: FloatArray


@dataclass(frozen=True)
class CapturedFrame:
    """A frame taken at rest.

    Attributes:
        image: The camera frame.
        q_rad: Joint positions at the frame's exposure (7,), [rad].
        T_base_flange: Flange pose at those joints (4, 4), [m].
        speed_m_s: End-effector speed at the exposure (a check that the arm was at rest).
    """

    image: ImageSample
    q_rad: FloatArray
    T_base_flange: FloatArray
    speed_m_s: float


class ArmPoser:
    """Moves the end-effector from pose to pose and captures frames at rest.

    Args:
        rig: The connected rig.
        speed_m_s: Peak Cartesian speed of a move, [m/s].
        angular_speed_rad_s: Mean angular speed of a move, [rad/s].
        min_move_s: Shortest move, [s].
        settle_s: Hold after a move before a frame counts, [s].
        joint_speed_rad_s: Peak joint speed of a move in joint space (the posture path), [rad/s].
        q_home_rad: Posture that inverse kinematics is pulled towards (keeps every solution
            on the same arm configuration branch; default Franka's ready pose).
    """

    def __init__(
        self,
        rig: Rig,
        *,
        speed_m_s: float = 0.3,
        angular_speed_rad_s: float = 0.6,
        min_move_s: float = 0.5,
        settle_s: float = 0.15,
        joint_speed_rad_s: float = 1.5,
        q_home_rad: FloatArray = Q_READY_RAD,
    ) -> None:
        self.rig = rig
        cfg = rig.config
        self.kin = rig.kinematics
        self.safety = SafetyLayer(cfg.safety, self.kin)
        self.speed_m_s = speed_m_s
        self.angular_speed_rad_s = angular_speed_rad_s
        self.min_move_s = min_move_s
        self.settle_s = settle_s
        self.joint_speed_rad_s = joint_speed_rad_s
        self.q_home_rad = np.array(q_home_rad, dtype=float)
        margin = cfg.safety.joint_margin_rad + EXTRA_JOINT_MARGIN_RAD
        self._q_lo, self._q_hi = Q_MIN_RAD + margin, Q_MAX_RAD - margin
        self._state = rig.arm.read_state()
        rig.arm.write_torque(self._state.tau_J_d)
        self.ctrl = CartesianAccelerationController(
            self.kin, cfg.control, q_posture_rad=self._state.q, R_ref=self._state.O_T_EE[:3, :3]
        )
        self._history: deque[RobotState] = deque(maxlen=200)

    def set_home(self, T_base_ee: FloatArray) -> FloatArray:
        """Make the IK solution of ``T_base_ee`` (from Franka's ready pose) the home posture:
        the centre pose of a calibration session, so that every view is planned on its
        configuration branch. Returns it; CalibrationError if it is unreachable."""
        try:
            q = self.kin.inverse_kinematics(T_base_ee[:3, 3], T_base_ee[:3, :3], Q_READY_RAD, q_posture=Q_READY_RAD)
        except PbhwError as exc:
            raise CalibrationError(
                f"the centre pose of the calibration views is unreachable ({exc}); place the board (or the region it "
                "is presented in) nearer the middle of the workspace"
            ) from exc
        self.q_home_rad = q
        return q

    @property
    def state(self) -> RobotState:
        """The newest arm state."""
        return self._state

    def plan(self, T_base_ee: FloatArray, q_seed: FloatArray | None = None) -> PlannedPose | None:
        """The pose with its IK solution, or None if it is unreachable within the joint
        soft limits (plus a margin), outside the safety workspace, or only on another arm
        configuration branch than the home posture's."""
        seed = self._state.q if q_seed is None else q_seed
        try:
            q = self.kin.inverse_kinematics(T_base_ee[:3, 3], T_base_ee[:3, :3], seed, q_posture=self.q_home_rad)
        except PbhwError:
            return None
        if np.any(q < self._q_lo) or np.any(q > self._q_hi):
            return None
        if np.abs(q - self.q_home_rad)[:6].max() > MAX_POSTURE_DEVIATION_RAD:
            return None
        ws_lo, ws_hi = (
            np.array(self.rig.config.safety.workspace_min_m),
            np.array(self.rig.config.safety.workspace_max_m),
        )
        if np.any(T_base_ee[:3, 3] < ws_lo) or np.any(T_base_ee[:3, 3] > ws_hi):
            return None
        return PlannedPose(np.array(T_base_ee, dtype=float), q)

    def _tick(self, p_ref: FloatArray, v_ref: FloatArray, a_ref: FloatArray) -> RobotState:
        arm, kin = self.rig.arm, self.kin
        state = arm.read_state()
        self._history.append(state)
        dyn = kin.compute(state.q, state.dq)
        cfg = self.rig.config.control
        a = (
            a_ref
            + cfg.reach_kp_per_s2 * (p_ref - dyn.O_T_EE[:3, 3])
            + cfg.reach_kd_per_s * (v_ref - dyn.J[:3] @ state.dq)
        )
        cmd = self.ctrl.compute(state, a, dyn)
        result = self.safety.filter(state, cmd.tau_Nm, dynamics=dyn)
        arm.write_torque(result.tau_Nm)
        if result.stopped:
            raise CalibrationError(
                f"the safety layer stopped the arm ({self.safety.stop_cause}); clear the workspace and run again"
            )
        self._state = state
        return state

    def move_to(self, pose: PlannedPose) -> RobotState:
        """Move to ``pose`` and settle there; returns the state at the end of the settle."""
        start = self._state.O_T_EE
        p0, p1 = start[:3, 3].copy(), pose.T_base_ee[:3, 3]
        R0 = start[:3, :3].copy()
        rot = np.asarray(pin.log3(R0.T @ pose.T_base_ee[:3, :3]))
        angle = float(np.linalg.norm(rot))
        duration = max(
            self.min_move_s,
            1.875 * float(np.linalg.norm(p1 - p0)) / self.speed_m_s,  # min-jerk peak speed = 1.875 d / T
            angle / self.angular_speed_rad_s,
            1.875 * float(np.abs(np.asarray(pose.q_rad) - self._state.q).max()) / self.joint_speed_rad_s,
        )
        q0 = self._state.q.copy()
        dq_posture = np.asarray(pose.q_rad) - q0
        dt = self.rig.arm.control_period_s
        t0 = self._state.time
        zero = np.zeros(3)
        with realtime_loop():
            for _ in range(round(duration / dt)):
                t = self._state.time - t0
                p_ref, v_ref, a_ref = min_jerk(p0, p1, duration, t)
                s = min(max(t / duration, 0.0), 1.0)
                progress = 10 * s**3 - 15 * s**4 + 6 * s**5  # the min-jerk profile, 0 -> 1
                self.ctrl.hold_orientation(R0 @ pin.exp3(rot * progress))
                self.ctrl.q_posture = q0 + progress * dq_posture
                self._tick(p_ref, v_ref, a_ref)
            self.ctrl.hold_orientation(pose.T_base_ee[:3, :3])
            self.ctrl.q_posture = np.array(pose.q_rad)
            for _ in range(round(self.settle_s / dt)):
                self._tick(p1, zero, zero)
        return self._state

    def hold_tick(self) -> RobotState:
        """One control tick holding the current end-effector position."""
        return self._tick(self._state.O_T_EE[:3, 3].copy(), np.zeros(3), np.zeros(3))

    def capture(self, camera: RgbCamera, timeout_s: float = 1.0, max_speed_m_s: float = 0.01) -> CapturedFrame:
        """Hold the pose until ``camera`` delivers a frame exposed now or later with the
        end-effector slower than ``max_speed_m_s`` at its exposure (a frame taken while the arm
        still moves would pair the image with joints of another instant); the frame with the
        joint positions at its exposure."""
        hold = self._state.O_T_EE[:3, 3].copy()
        zero = np.zeros(3)
        t_start = self._state.time
        dt = self.rig.arm.control_period_s
        seen = -1
        fastest = 0.0
        with realtime_loop():
            for _ in range(max(1, math.ceil(timeout_s / dt))):
                self._tick(hold, zero, zero)
                frame = camera.latest()
                if frame is None or frame.time < t_start or frame.seq == seen:
                    continue
                seen = frame.seq
                at = min(self._history, key=lambda s: abs(s.time - frame.time))
                dyn = self.kin.compute(at.q, at.dq)
                speed = float(np.linalg.norm(dyn.J[:3] @ at.dq))
                if speed > max_speed_m_s:
                    fastest = max(fastest, speed)
                    continue
                return CapturedFrame(
                    image=frame, q_rad=np.array(at.q), T_base_flange=self.kin.pose(at.q, FLANGE_SITE), speed_m_s=speed
                )
        if seen < 0:
            raise CalibrationError(
                f"{camera.name}: no frame within {timeout_s} s of holding a pose; check that the camera streams"
            )
        raise CalibrationError(
            f"the arm did not come to rest within {timeout_s} s at a calibration pose (end-effector at "
            f"{fastest * 1e3:.1f} mm/s, limit {max_speed_m_s * 1e3:.0f} mm/s); check the controller gains and payload"
        )
