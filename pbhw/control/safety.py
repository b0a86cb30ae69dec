"""The one safety layer between every controller and every arm, in sim as on the bench.

Every torque command passes :meth:`SafetyLayer.filter` before ``Arm.write_torque``. In order:

0. **non_finite_state**: a NaN/Inf anywhere in what the layer reads (the state's time, ``q``,
   ``dq``, ``tau_J_d``, ``tau_ext_hat_filtered``, ``O_T_EE``, the command time, or the
   contact-force estimate from the controller's model terms) latches a stop and brakes, whatever
   the command: every limit check below is a comparison that NaN would pass;
1. **invalid**: a wrong-shape, non-real or NaN/Inf command raises InvalidCommandError and is
   not sent;
2. **stop / watchdog**: after a latched stop (contact force, non-finite input), or when the
   command is older than the watchdog timeout (or missing), the command is replaced by joint
   damping (braking) until ``reset()`` / a fresh command;
3. **contact_force**: the contact force estimated from ``tau_ext_hat_filtered`` above its
   limit latches a stop (the motion stops; the arm is held by braking);
4. **joint_limit**: inside the soft zone near a joint limit a spring-damper pushes back;
   **joint_velocity**: a joint faster than a fraction of Franka's velocity limit is braked
   (before the robot's own joint_velocity_violation stops it);
5. **workspace**: outside the Cartesian box a spring-damper force (through J^T) pushes back;
6. **torque_limit**: per-joint clamp;
7. **rate_limit**: at most ``rate_limit_Nm_per_tick`` change from the previous command
   (``tau_J_d``), so the arm never sees a torque discontinuity.

Every intervention is counted per tick in :attr:`SafetyLayer.counts`, logged when it starts,
and reported in the returned :class:`SafetyResult`, which carries the torque actually sent.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from pbhw.control.force_estimation import wrench_from_joint_torques
from pbhw.control.kinematics import ArmDynamics, ArmKinematics
from pbhw.control.osc_kernel import (
    STATE_NON_FINITE,
    STATE_OUTSIDE,
    all_finite,
    consistent_force,
    limit_torque,
    state_check,
)
from pbhw.control.safety_kernel import nominal_tick
from pbhw.errors import InvalidCommandError
from pbhw.franka_constants import DOF, DQ_MAX_RAD_S, Q_MAX_RAD, Q_MIN_RAD
from pbhw.interfaces.arm import validate_torque
from pbhw.rig_config import SafetyConfig
from pbhw.samples import FloatArray, RobotState

log = logging.getLogger(__name__)

INTERVENTIONS = (
    "invalid",
    "stopped",
    "watchdog",
    "contact_force",
    "joint_limit",
    "joint_velocity",
    "workspace",
    "torque_limit",
    "rate_limit",
    "non_finite_state",  # last: the trial log's intervention bits keep their positions
)


class SafetyResult(NamedTuple):
    """What the safety layer did to one command.

    Attributes:
        tau_Nm: The torque to send (7,).
        tau_requested_Nm: The controller's command (7,) (zeros when there was none).
        interventions: Names of the interventions applied this tick (see INTERVENTIONS).
        stopped: Whether a stop is latched.
        contact_force_N: The contact-force estimate used for the check (3,); NaN when the state
            was not finite.
    """

    tau_Nm: FloatArray
    tau_requested_Nm: FloatArray
    interventions: tuple[str, ...]
    stopped: bool
    contact_force_N: FloatArray


@dataclass(frozen=True, slots=True)
class SafetyEvent:
    """The start of an intervention: when, which, and why."""

    time_s: float
    kind: str
    detail: str


class SafetyLayer:
    """Keeps torque commands inside the arm's contract and the rig's safety limits."""

    def __init__(self, config: SafetyConfig, kinematics: ArmKinematics) -> None:
        self.config = config
        self.kin = kinematics
        self.tau_limit = np.array(config.torque_limit_Nm)
        self.ws_min = np.array(config.workspace_min_m)
        self.ws_max = np.array(config.workspace_max_m)
        self.soft_min = Q_MIN_RAD + config.joint_margin_rad
        self.soft_max = Q_MAX_RAD - config.joint_margin_rad
        # Joint soft limits and the workspace box stacked, for one test on the nominal path.
        self.dq_soft = config.joint_velocity_fraction * DQ_MAX_RAD_S
        self._nominal_lo = np.concatenate((self.soft_min, self.ws_min, -self.dq_soft))
        self._nominal_hi = np.concatenate((self.soft_max, self.ws_max, self.dq_soft))
        self.counts: dict[str, int] = dict.fromkeys(INTERVENTIONS, 0)
        self.events: list[SafetyEvent] = []
        self.stop_cause = ""
        self._active: frozenset[str] = frozenset()
        self._last_tau_Nm = np.zeros(DOF)  # the rate limit's reference when tau_J_d is not finite

    @property
    def stopped(self) -> bool:
        return bool(self.stop_cause)

    def reset(self) -> None:
        """Clear a latched stop (after the cause is dealt with, e.g. the arm retracted)."""
        if self.stop_cause:
            log.info("safety stop cleared (was: %s)", self.stop_cause)
        self.stop_cause = ""

    def reset_counts(self) -> None:
        self.counts = dict.fromkeys(INTERVENTIONS, 0)
        self.events = []
        self._active = frozenset()

    def _record(self, t: float, kinds: list[str], details: dict[str, str]) -> None:
        for k in kinds:
            self.counts[k] += 1
        now = frozenset(kinds)
        for k in kinds:
            if k in self._active:
                continue
            detail = details.get(k, "")
            self.events.append(SafetyEvent(t, k, detail))
            log.warning("safety: %s at t=%.3f s %s", k, t, detail)
        self._active = now

    def brake(self, state: RobotState) -> FloatArray:
        """A braking command (joint damping), rate-limited from the previous command; finite
        even for a non-finite state (a NaN velocity is not damped, a NaN ``tau_J_d`` is replaced
        by the last command this layer returned)."""
        if self._check(state) != STATE_NON_FINITE:
            tau = -self.config.stop_damping_Nm_s_per_rad * state.dq
            return self._limit(tau, state.tau_J_d)[0]
        return self._finite_brake(state)[0]

    def _check(self, state: RobotState) -> int:
        """:func:`~pbhw.control.osc_kernel.state_check` of ``state`` against the nominal box."""
        return state_check(
            state.time,
            state.q,
            state.dq,
            state.tau_J_d,
            state.tau_ext_hat_filtered,
            state.O_T_EE,
            self._nominal_lo,
            self._nominal_hi,
        )

    def _finite_brake(self, state: RobotState) -> tuple[FloatArray, bool, bool]:
        dq = np.asarray(state.dq, dtype=float)
        tau = -self.config.stop_damping_Nm_s_per_rad * np.where(np.isfinite(dq), dq, 0.0)
        tau_J_d = np.asarray(state.tau_J_d, dtype=float)
        tau_prev = np.where(np.isfinite(tau_J_d), tau_J_d, self._last_tau_Nm)
        return self._limit(tau, tau_prev)

    def _non_finite_stop(self, state: RobotState, tau_Nm: ArrayLike | None, detail: str) -> SafetyResult:
        """Latch a stop for a non-finite input and brake (finite, within the rate limit)."""
        if not self.stopped:
            self.stop_cause = f"non-finite input: {detail}"
        kinds = ["non_finite_state", "stopped"]
        tau, torque_hit, rate_hit = self._finite_brake(state)
        if torque_hit:
            kinds.append("torque_limit")
        if rate_hit:
            kinds.append("rate_limit")
        self._record(state.time, kinds, {"non_finite_state": detail})
        self._last_tau_Nm = tau
        requested = np.zeros(DOF)
        if tau_Nm is not None:
            try:
                requested = np.asarray(tau_Nm, dtype=float).reshape(DOF)
            except (TypeError, ValueError):
                requested = np.full(DOF, np.nan)
        return SafetyResult(tau, requested, tuple(kinds), True, np.full(3, np.nan))

    def _limit(self, tau: FloatArray, tau_prev: FloatArray) -> tuple[FloatArray, bool, bool]:
        """Clamp to the torque limits, then to the rate limit from ``tau_prev``; which acted."""
        limited, torque_hit, rate_hit = limit_torque(tau, tau_prev, self.tau_limit, self.config.rate_limit_Nm_per_tick)
        return limited, bool(torque_hit), bool(rate_hit)

    def _push_back(
        self, state: RobotState, J: FloatArray, tau: FloatArray, kinds: list[str], details: dict[str, str]
    ) -> FloatArray:
        """Spring-dampers out of the joint soft zones and back into the workspace box, and
        braking of joints that move too fast."""
        q, dq = state.q, state.dq
        cfg = self.config
        below, above = q < self.soft_min, q > self.soft_max
        if (below | above).any():
            k, d = cfg.joint_limit_stiffness_Nm_per_rad, cfg.joint_limit_damping_Nm_s_per_rad
            push = np.where(below, k * (self.soft_min - q), 0.0) + np.where(above, k * (self.soft_max - q), 0.0)
            tau += push - np.where(below | above, d * dq, 0.0)
            kinds.append("joint_limit")
            details["joint_limit"] = f"joints {[int(i) + 1 for i in np.flatnonzero(below | above)]} in the soft zone"

        fast = np.abs(dq) > self.dq_soft
        if fast.any():
            excess = dq - np.clip(dq, -self.dq_soft, self.dq_soft)
            tau -= cfg.joint_velocity_damping_Nm_s_per_rad * excess
            kinds.append("joint_velocity")
            details["joint_velocity"] = (
                f"joints {[int(i) + 1 for i in np.flatnonzero(fast)]} above {cfg.joint_velocity_fraction:.0%} of dq_max"
            )

        p = state.O_T_EE[:3, 3]
        out_of_box = (p < self.ws_min) | (p > self.ws_max)
        if out_of_box.any():
            v = J[:3] @ dq
            err = np.clip(p, self.ws_min, self.ws_max) - p
            force = cfg.workspace_stiffness_N_per_m * err - np.where(
                out_of_box, cfg.workspace_damping_N_s_per_m * v, 0.0
            )
            tau += J[:3].T @ force
            kinds.append("workspace")
            details["workspace"] = f"end-effector at {np.round(p, 3).tolist()} outside the box"

        return tau

    def _requested(self, state: RobotState, tau_Nm: ArrayLike | None) -> FloatArray:
        """The controller's command (7,) [Nm], validated (zeros when there is none); an
        invalid one is recorded and its InvalidCommandError raised."""
        if tau_Nm is None:
            return np.zeros(DOF)
        try:
            if (
                isinstance(tau_Nm, np.ndarray)
                and tau_Nm.dtype == np.float64
                and tau_Nm.shape == (DOF,)
                and all_finite(tau_Nm)
            ):
                return tau_Nm
            return validate_torque(tau_Nm)
        except InvalidCommandError as exc:
            self._record(state.time, ["invalid"], {"invalid": str(exc)})
            raise

    def _jacobian_and_contact_force(
        self, state: RobotState, dynamics: ArmDynamics | None
    ) -> tuple[FloatArray, FloatArray]:
        """The Jacobian (6, 7) at ``state`` and the contact-force estimate (3,) [N] from
        ``tau_ext_hat_filtered`` (through the model terms when the controller has them)."""
        if dynamics is not None:
            J = dynamics.J
            # Dynamically consistent inverse of tau_ext = J^T F: F = Lambda J M^-1 tau_ext
            # (equal to the least-squares wrench when the contact is at the end-effector).
            return J, consistent_force(dynamics.Lambda, J, dynamics.Minv, state.tau_ext_hat_filtered)
        J = self.kin.jacobian(state.q)
        return J, wrench_from_joint_torques(J, state.tau_ext_hat_filtered)[:3]

    def _stop_or_watchdog(
        self,
        state: RobotState,
        tau_Nm: ArrayLike | None,
        requested: FloatArray,
        command_time_s: float | None,
        kinds: list[str],
        details: dict[str, str],
    ) -> FloatArray:
        """Braking (joint damping) while a stop is latched, or when the command is missing or
        older than the watchdog timeout; else ``requested`` itself (the push-back works on a
        copy). Appends the intervention to ``kinds`` / ``details``."""
        cfg = self.config
        stale = tau_Nm is None or (command_time_s is not None and state.time - command_time_s > cfg.watchdog_timeout_s)
        if self.stopped:
            kinds.append("stopped")
            return -cfg.stop_damping_Nm_s_per_rad * state.dq
        if stale:
            kinds.append("watchdog")
            age = "none" if tau_Nm is None or command_time_s is None else f"{state.time - command_time_s:.3f} s"
            details["watchdog"] = f"command age {age} > {cfg.watchdog_timeout_s} s"
            return -cfg.stop_damping_Nm_s_per_rad * state.dq
        return requested

    def filter(
        self,
        state: RobotState,
        tau_Nm: ArrayLike | None,
        *,
        command_time_s: float | None = None,
        dynamics: ArmDynamics | None = None,
    ) -> SafetyResult:
        """The safe torque for this tick.

        Args:
            state: The arm state of this tick.
            tau_Nm: The controller's command (7,), excluding gravity; None if it produced none.
            command_time_s: When the controller computed it (clock of ``state.time``); the
                watchdog brakes if it is older than ``watchdog_timeout_s``. None: fresh.
            dynamics: Model terms at ``state`` if the controller has them (saves a Pinocchio
                call); otherwise the Jacobian is computed here.
        """
        cfg = self.config
        if (
            dynamics is not None
            and not self.stop_cause
            and not self._active
            and type(tau_Nm) is np.ndarray
            and tau_Nm.dtype == np.float64
            and tau_Nm.shape == (DOF,)
            and (
                command_time_s is None
                or (math.isfinite(command_time_s) and state.time - command_time_s <= cfg.watchdog_timeout_s)
            )
        ):
            # The nominal tick in one compiled call; anything else takes the full path below.
            f_c = np.empty(3)
            if nominal_tick(
                state.time, state.q, state.dq, state.tau_J_d, state.tau_ext_hat_filtered, state.O_T_EE,
                self._nominal_lo, self._nominal_hi, tau_Nm, dynamics.Lambda, dynamics.J, dynamics.Minv,
                self.tau_limit, cfg.rate_limit_Nm_per_tick, cfg.contact_force_limit_N, f_c,
            ):  # fmt: skip
                tau = tau_Nm.copy()
                self._last_tau_Nm = tau
                return SafetyResult(tau, tau_Nm, (), False, f_c)
        return self._filter_full(state, tau_Nm, command_time_s, dynamics)

    def _filter_full(
        self,
        state: RobotState,
        tau_Nm: ArrayLike | None,
        command_time_s: float | None,
        dynamics: ArmDynamics | None,
    ) -> SafetyResult:
        """:meth:`filter` with every check in order (every tick that is not nominal)."""
        cfg = self.config
        # One compiled test of the whole state: finiteness first (every limit below is a
        # comparison that NaN passes), then the nominal box for the push-back further down.
        check = self._check(state)
        if check == STATE_NON_FINITE or (command_time_s is not None and not math.isfinite(command_time_s)):
            return self._non_finite_stop(state, tau_Nm, _non_finite_detail(state, command_time_s))
        kinds: list[str] = []
        details: dict[str, str] = {}
        requested = self._requested(state, tau_Nm)
        J, f_c = self._jacobian_and_contact_force(state, dynamics)
        f_norm = float(np.sqrt(f_c @ f_c))
        if not math.isfinite(f_norm):
            detail = f"contact-force estimate {np.round(f_c, 3).tolist()} from the model terms and tau_ext_hat_filtered"
            return self._non_finite_stop(state, tau_Nm, detail)
        if not self.stopped and f_norm > cfg.contact_force_limit_N:
            self.stop_cause = f"contact force {f_norm:.1f} N above the limit {cfg.contact_force_limit_N} N"
            kinds.append("contact_force")
            details["contact_force"] = self.stop_cause

        tau = self._stop_or_watchdog(state, tau_Nm, requested, command_time_s, kinds, details)
        if check == STATE_OUTSIDE:
            tau = self._push_back(state, J, tau.copy(), kinds, details)
        tau, torque_hit, rate_hit = self._limit(tau, state.tau_J_d)
        if torque_hit:
            kinds.append("torque_limit")
        if rate_hit:
            kinds.append("rate_limit")
        if kinds or self._active:
            self._record(state.time, kinds, details)
        self._last_tau_Nm = tau
        return SafetyResult(
            tau_Nm=tau,
            tau_requested_Nm=requested,
            interventions=tuple(kinds),
            stopped=self.stopped,
            contact_force_N=f_c,
        )


def _non_finite_detail(state: RobotState, command_time_s: float | None) -> str:
    """Which inputs are not finite, e.g. ``q[4]=nan, O_T_EE[2,3]=inf`` (joints from 1)."""
    parts = [
        f"{name}={value}"
        for name, value in (("time", state.time), ("command_time_s", command_time_s))
        if value is not None and not math.isfinite(value)
    ]
    for name in ("q", "dq", "tau_J_d", "tau_ext_hat_filtered"):
        arr = np.asarray(getattr(state, name), dtype=float)
        parts += [f"{name}[{int(i) + 1}]={arr[i]}" for i in np.flatnonzero(~np.isfinite(arr))]
    T = np.asarray(state.O_T_EE, dtype=float)
    parts += [f"O_T_EE[{int(r)},{int(c)}]={T[r, c]}" for r, c in np.argwhere(~np.isfinite(T))]
    return ", ".join(parts)
