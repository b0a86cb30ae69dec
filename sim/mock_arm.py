"""The mock Franka arm: the MuJoCo arm under libfranka's torque contract.

What it enforces, as the real robot does (see :mod:`pbhw.interfaces.arm`):

* ``read_state()`` advances the world by one control tick with the current command, then
  returns the state; ``tau_J_d`` echoes the command the robot applied;
* the robot adds gravity itself (MuJoCo's gravity compensation on the arm bodies);
* a command change above 1 Nm per tick raises :class:`TorqueDiscontinuityError`, one beyond a
  joint's torque limit :class:`TorqueLimitError`, a NaN/Inf or wrong-shape command, or one of
  anything but real numbers (strings, bools, complex), :class:`InvalidCommandError` (never
  applied; the real driver's check, :func:`~pbhw.interfaces.arm.validate_torque`); a tick
  without a command reuses the previous one and 20 in a row stop the arm
  (:class:`CommunicationError`);
* external forces beyond the collision thresholds (per-joint external torque, or the contact
  force norm) trigger a reflex: the brakes hold the arm and every ``write_torque`` raises
  :class:`ReflexError` until ``recover()``; joint position or velocity limit violations stop
  it likewise;
* ``tau_J`` is the link-side joint torque (command + gravity) with sensor noise;
  ``tau_ext_hat_filtered`` is the external joint torque from the contacts on the arm, with
  estimation noise, low-pass filtered as the robot's own estimate is.
"""

from __future__ import annotations

import mujoco
import numpy as np
from numpy.typing import ArrayLike

from pbhw.control.osc_kernel import torque_command_violation
from pbhw.errors import (
    ArmError,
    CommunicationError,
    JointLimitError,
    JointVelocityError,
    ReflexError,
    TorqueDiscontinuityError,
    TorqueLimitError,
)
from pbhw.franka_constants import (
    DOF,
    DQ_MAX_RAD_S,
    MAX_MISSED_COMMANDS,
    Q_MAX_RAD,
    Q_MIN_RAD,
    TAU_MAX_NM,
    TAU_RATE_MAX_NM_PER_TICK,
)
from pbhw.interfaces import Arm, requires_connection
from pbhw.interfaces.arm import validate_torque
from pbhw.rig_config import ArmConfig, FaultConfig
from pbhw.samples import FloatArray, Health, RobotMode, RobotState
from pbhw.sim.arm_state_kernel import STATE_VALUES, arm_contacts, assemble_state, limits_exceeded
from pbhw.sim.faults import FaultInjector
from pbhw.sim.world import SimWorld

# Numerical slack on the contract checks (commands computed to exactly 1 Nm must pass).
_RATE_EPS_NM = 1e-9
_LIMIT_EPS_RAD = 2e-3
_NOISE_BLOCK_TICKS = 1024  # sensor noise is drawn for this many ticks at once (the same stream)
ARM_FAULT_KINDS = ("reflex",)
"""The fault kinds the mock arm takes (``RigConfig.faults`` addressed to ``arm``)."""


class MockArm(Arm):
    """A simulated Franka arm behind the :class:`~pbhw.interfaces.Arm` interface."""

    def __init__(
        self, world: SimWorld, config: ArmConfig, faults: tuple[FaultConfig, ...] = (), name: str = "arm"
    ) -> None:
        super().__init__(name)
        self.world = world
        self.config = config
        self._rng = world.rngs["arm"]
        self._faults = FaultInjector(faults, name, world.rngs["faults"], allowed_kinds=ARM_FAULT_KINDS)
        self._connected = False
        self._tau_cmd = np.zeros(DOF)
        self._tau_ext_filtered = np.zeros(DOF)
        dt = config.control_period_s
        self._ext_alpha = dt / (dt + 1.0 / (2.0 * np.pi * config.tau_ext_filter_cutoff_Hz))
        self._torque_threshold = np.array(config.collision_torque_threshold_Nm)
        self._missed = 0
        self._written = True
        self._error: ArmError | None = None
        self._q_hold = np.zeros(DOF)
        self._counters = {"ticks": 0, "reflexes": 0, "errors": 0, "missed_commands": 0}
        self._f6 = np.zeros(6)
        self._qfrc_ext = np.zeros(world.model.nv)
        self._no_ext = np.zeros(DOF)
        self._q_lo = Q_MIN_RAD - _LIMIT_EPS_RAD
        self._q_hi = Q_MAX_RAD + _LIMIT_EPS_RAD
        self._noise_scale = np.repeat(
            [config.q_noise_std_rad, config.tau_J_noise_std_Nm, config.tau_ext_noise_std_Nm], DOF
        )
        self._noise_block = np.empty((0, 3 * DOF))
        self._noise_row = 0
        m, d = world.model, world.data
        self._body_on_arm = np.zeros(m.nbody, dtype=np.bool_)
        self._body_on_arm[list(world.arm_body_ids)] = True
        # Views into the world's MjData (valid for its lifetime): no per-tick indexing.
        q_adr, dof_adr = world.arm_qpos_adr, world.arm_dof_adr
        if not (np.array_equal(q_adr, np.arange(q_adr[0], q_adr[0] + DOF))
                and np.array_equal(dof_adr, np.arange(dof_adr[0], dof_adr[0] + DOF))):  # fmt: skip
            raise ArmError("the arm's joints must be contiguous in qpos and qvel")
        self._q_view = d.qpos[q_adr[0] : q_adr[0] + DOF]
        self._dq_view = d.qvel[dof_adr[0] : dof_adr[0] + DOF]
        self._gravcomp_view = d.qfrc_gravcomp[dof_adr[0] : dof_adr[0] + DOF]
        self._ee_pos_view = d.site_xpos[world.ee_site_id]
        self._ee_xmat_view = d.site_xmat[world.ee_site_id]

    # -- lifecycle -------------------------------------------------------------------------
    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        self._connected = True
        self._tau_cmd[:] = 0.0
        self._missed = 0
        self._written = True

    def close(self) -> None:
        if self._connected:
            self.world.data.ctrl[self.world.arm_actuator_ids] = 0.0
        self._connected = False

    def health(self) -> Health:
        err = self._error
        detail = "ok" if err is None else f"stopped: {err.franka_error}: {err}"
        return Health(self._connected, self._connected and err is None, detail, dict(self._counters))

    @property
    def control_period_s(self) -> float:
        return self.config.control_period_s

    @property
    def collision_thresholds(self) -> tuple[np.ndarray, float]:
        return self._torque_threshold.copy(), self.config.collision_force_threshold_N

    @property
    def error(self) -> ArmError | None:
        """The error that stopped the arm, or None."""
        return self._error

    # -- contract --------------------------------------------------------------------------
    def _stop(self, error: ArmError) -> ArmError:
        """Enter the stopped state: brakes hold the current joint positions."""
        if self._error is None:
            self._error = error
            self._counters["errors"] += 1
            if isinstance(error, ReflexError):
                self._counters["reflexes"] += 1
            self._q_hold = np.array(self.world.data.qpos[self.world.arm_qpos_adr])
            self._tau_cmd[:] = 0.0
            self.world.data.ctrl[self.world.arm_actuator_ids] = 0.0
        return self._error

    @requires_connection
    def write_torque(self, tau_Nm: ArrayLike) -> None:
        if isinstance(tau_Nm, np.ndarray) and tau_Nm.shape == (DOF,) and tau_Nm.dtype == np.float64:
            tau = tau_Nm
        else:
            tau = validate_torque(tau_Nm)
        code = torque_command_violation(tau, self._tau_cmd, TAU_RATE_MAX_NM_PER_TICK + _RATE_EPS_NM, TAU_MAX_NM)
        if code >= 200:
            validate_torque(tau)  # raises InvalidCommandError naming the joints; never applied
        if self._error is not None:
            raise type(self._error)(f"arm is stopped ({self._error}); call recover() first")
        if 0 <= code < 100:
            step = abs(tau[code] - self._tau_cmd[code])
            raise self._stop(
                TorqueDiscontinuityError(
                    f"joint {code + 1} torque jumped {step:.3f} Nm in one tick "
                    f"(limit {TAU_RATE_MAX_NM_PER_TICK} Nm per tick)"
                )
            )
        if code >= 100:
            j = code - 100
            raise self._stop(
                TorqueLimitError(f"joint {j + 1} torque {tau[j]:.2f} Nm beyond its limit ±{TAU_MAX_NM[j]} Nm")
            )
        tau = tau.copy()
        self._tau_cmd = tau
        self.world.data.ctrl[self.world.arm_ctrl] = tau
        self._written = True
        self._missed = 0

    @requires_connection
    def recover(self) -> None:
        self._error = None
        self._tau_cmd = np.zeros(DOF)
        self.world.data.ctrl[self.world.arm_actuator_ids] = 0.0
        self._tau_ext_filtered[:] = 0.0
        self._missed = 0
        self._written = True

    def _external_torque(self) -> tuple[FloatArray, float]:
        """True external joint torques from the contacts on the arm, and the norm of the
        total contact force on it in [N]."""
        m, d, w = self.world.model, self.world.data, self.world
        on_arm = arm_contacts(d.contact.geom, m.geom_bodyid, self._body_on_arm)
        if on_arm.shape[0] == 0:
            return self._no_ext, 0.0
        qfrc = self._qfrc_ext
        qfrc[:] = 0.0
        total = np.zeros(3)
        for i in on_arm:
            con = d.contact[i]
            b1 = int(m.geom_bodyid[con.geom1])
            on1 = bool(self._body_on_arm[b1])
            mujoco.mj_contactForce(m, d, i, self._f6)
            # Contact-frame force (normal first) to world; it acts on geom2, opposite on geom1.
            f_world = con.frame.reshape(3, 3).T @ self._f6[:3]
            f_on_arm = -f_world if on1 else f_world
            total += f_on_arm
            body = b1 if on1 else int(m.geom_bodyid[con.geom2])
            mujoco.mj_applyFT(m, d, f_on_arm, np.zeros(3), con.pos, body, qfrc)
        return qfrc[w.arm_dof_adr].copy(), float(np.linalg.norm(total))

    def _noise(self) -> FloatArray:
        """This tick's sensor noise (21,): q, tau_J, tau_ext. Drawn in blocks from the arm's
        stream, which gives the very values of one draw per tick."""
        if self._noise_row >= self._noise_block.shape[0]:
            self._noise_block = self._rng.standard_normal((_NOISE_BLOCK_TICKS, 3 * DOF)) * self._noise_scale
            self._noise_row = 0
        row = self._noise_block[self._noise_row]
        self._noise_row += 1
        return row

    @requires_connection
    def read_state(self) -> RobotState:
        w, d = self.world, self.world.data
        if not self._written:
            self._missed += 1
            self._counters["missed_commands"] += 1
            if self._missed >= MAX_MISSED_COMMANDS and self._error is None:
                self._stop(CommunicationError(f"{self._missed} control ticks in a row without a command"))
        self._written = False
        w.step()
        self._counters["ticks"] += 1
        if self._error is not None:
            d.qpos[w.arm_qpos_adr] = self._q_hold
            d.qvel[w.arm_dof_adr] = 0.0
            mujoco.mj_forward(w.model, d)

        q, dq = self._q_view, self._dq_view
        tau_ext, force_N = self._external_torque() if d.ncon else (self._no_ext, 0.0)
        now = w.clock.now()
        if self._error is None:
            self._check_limits(q, dq, tau_ext, force_N, now)

        out = np.empty(STATE_VALUES)
        assemble_state(
            q, dq, self._gravcomp_view, self._ee_pos_view, self._ee_xmat_view, self._tau_cmd, tau_ext,
            self._noise(), self._ext_alpha, self._tau_ext_filtered, out,
        )  # fmt: skip
        error = self._error
        return RobotState(
            time=now,
            host_time=now,
            q=out[:DOF],
            dq=out[DOF : 2 * DOF],
            tau_J=out[2 * DOF : 3 * DOF],
            tau_J_d=out[3 * DOF : 4 * DOF],
            tau_ext_hat_filtered=out[4 * DOF : 5 * DOF],
            O_T_EE=out[5 * DOF :].reshape(4, 4),
            robot_mode=RobotMode.MOVE if error is None else RobotMode.REFLEX,
            last_error="" if error is None else error.franka_error,
        )

    def _check_limits(self, q: FloatArray, dq: FloatArray, tau_ext: FloatArray, force_N: float, t: float) -> None:
        injected = None if self._faults.empty else self._faults.onset("reflex", t)
        if injected is not None:
            self._stop(ReflexError(f"injected reflex fault at t={t:.3f} s"))
            return
        # One compiled test on the nominal path; the details only when something is off.
        if not limits_exceeded(
            q, dq, tau_ext, force_N, self._q_lo, self._q_hi, DQ_MAX_RAD_S, self._torque_threshold,
            self.config.collision_force_threshold_N,
        ):  # fmt: skip
            return
        over = np.abs(tau_ext) > self._torque_threshold
        if over.any():
            j = int(np.flatnonzero(over)[0])
            err: ArmError = ReflexError(
                f"joint {j + 1} external torque {tau_ext[j]:.1f} Nm beyond the collision threshold "
                f"{self._torque_threshold[j]:.1f} Nm"
            )
            err.franka_error = "joint_reflex"
            self._stop(err)
        elif force_N > self.config.collision_force_threshold_N:
            self._stop(
                ReflexError(
                    f"contact force {force_N:.1f} N beyond the collision threshold "
                    f"{self.config.collision_force_threshold_N:.1f} N"
                )
            )
        elif ((q < self._q_lo) | (q > self._q_hi)).any():
            j = int(np.flatnonzero((q < self._q_lo) | (q > self._q_hi))[0])
            self._stop(JointLimitError(f"joint {j + 1} at {q[j]:.4f} rad outside [{Q_MIN_RAD[j]}, {Q_MAX_RAD[j]}]"))
        elif (np.abs(dq) > DQ_MAX_RAD_S).any():
            j = int(np.argmax(np.abs(dq) / DQ_MAX_RAD_S))
            self._stop(JointVelocityError(f"joint {j + 1} velocity {dq[j]:.3f} rad/s beyond ±{DQ_MAX_RAD_S[j]}"))
