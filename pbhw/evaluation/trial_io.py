"""One trial's input and output on the rig, logged: each control tick reads the arm's state and
commands a desired end-effector acceleration through the operational-space controller and the
safety layer; the reward sensor's readings, where missing readings are waited out for
``stale_reward_s``; on the ticks, minimum-jerk paths, position holds and braking to rest. The
protocol's phases (:class:`pbhw.evaluation.trial_runner.TrialRunner`) are built on it.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import numpy as np

from pbhw.control.kinematics import ArmDynamics
from pbhw.control.osc import CartesianAccelerationController
from pbhw.control.safety import INTERVENTIONS, SafetyLayer
from pbhw.control.trajectory import min_jerk
from pbhw.errors import ArmError, DeviceError, ReflexError
from pbhw.evaluation.protocol import PHASES, TrialAbortError, TrialInterruptedError, TrialSpec
from pbhw.evaluation.trial_log import TrialLogWriter
from pbhw.rig import Rig
from pbhw.samples import FloatArray, RewardSample, RobotMode, RobotState
from pbhw.tasks import is_success, reward_progress

AccelFn = Callable[[RobotState, ArmDynamics, FloatArray, FloatArray], FloatArray]
"""(state, dynamics, p_EE [m], v_EE [m/s]) -> desired acceleration (3,) [m/s^2]."""


def constant_accel(a_m_s2: FloatArray) -> AccelFn:
    """An AccelFn that commands ``a_m_s2`` (held between policy steps)."""

    def accel(state: RobotState, dyn: ArmDynamics, p: FloatArray, v: FloatArray) -> FloatArray:
        return a_m_s2

    return accel


class TrialIO:
    """One trial's ticks, reward readings, paths, holds and braking on a connected rig (see the
    module docstring); :attr:`phase` is logged with every tick.

    Args:
        rig: The connected rig.
        spec: The trial (its task judges the reward readings; its protocol holds the gains,
            the braking time and ``stale_reward_s``).
        log: The trial's log, which every tick and reading is appended to.
        stop: Set to interrupt (Ctrl-C); checked every tick.
    """

    def __init__(self, rig: Rig, spec: TrialSpec, log: TrialLogWriter, stop: threading.Event | None = None) -> None:
        self.rig = rig
        self.spec = spec
        self.stop = stop or threading.Event()
        self.cfg = spec.protocol
        self.kin = rig.kinematics
        self.safety = SafetyLayer(rig.config.safety, rig.kinematics)
        self.dt = rig.arm.control_period_s
        self.phase = "move"
        self.log = log
        self._n_safety_events = 0
        self._ctrl: CartesianAccelerationController | None = None
        self._last_state: RobotState | None = None
        self._reward_fault_since: float | None = None
        self._reward_error = ""
        self._last_reward: RewardSample | None = None

    # -- one control tick --------------------------------------------------------------------
    def _read(self) -> RobotState:
        state = self.rig.arm.read_state()
        self._last_state = state
        if self.stop.is_set():
            raise TrialInterruptedError("interrupted")
        return state

    def _tick(self, accel: AccelFn) -> tuple[RobotState, FloatArray, FloatArray]:
        """Read the state, command ``accel`` through OSC + safety, log; returns (state, p, v)."""
        state = self._read()
        dyn = self.kin.compute(state.q, state.dq)
        p = dyn.O_T_EE[:3, 3]
        v = dyn.J[:3] @ state.dq
        if state.robot_mode == RobotMode.REFLEX or state.last_error:
            raise self._arm_abort(None, state)
        assert self._ctrl is not None
        a_des = np.asarray(accel(state, dyn, p, v), dtype=float)
        cmd = self._ctrl.compute(state, a_des, dyn)
        result = self.safety.filter(state, cmd.tau_Nm, dynamics=dyn)
        try:
            self.rig.arm.write_torque(result.tau_Nm)
        except ArmError as exc:
            self._log_tick(state, p, v, a_des, cmd.a_cmd_m_s2, cmd.tau_Nm, result.tau_Nm, result.interventions)
            raise self._arm_abort(exc, state) from exc
        self._log_tick(state, p, v, a_des, cmd.a_cmd_m_s2, cmd.tau_Nm, result.tau_Nm, result.interventions)
        if result.stopped and self.phase not in ("recover", "brake"):
            raise TrialAbortError("safety_stop", self.safety.stop_cause)
        return state, p, v

    def _arm_abort(self, exc: ArmError | None, state: RobotState) -> TrialAbortError:
        err = exc if exc is not None else getattr(self.rig.arm, "error", None)
        name = getattr(err, "franka_error", state.last_error or "arm_error")
        cause = "reflex" if isinstance(err, ReflexError) or "reflex" in str(name) else "arm_error"
        return TrialAbortError(cause, f"{name}: {err}" if err is not None else str(name))

    def _log_tick(
        self,
        state: RobotState,
        p: FloatArray,
        v: FloatArray,
        a_des: FloatArray,
        a_cmd: FloatArray,
        tau_req: FloatArray,
        tau_sent: FloatArray,
        interventions: tuple[str, ...],
    ) -> None:
        bits = 0
        for k in interventions:
            bits |= 1 << INTERVENTIONS.index(k)
        self.log.append(
            "robot",
            time_s=state.time,
            q_rad=state.q,
            dq_rad_s=state.dq,
            tau_J_Nm=state.tau_J,
            tau_ext_Nm=state.tau_ext_hat_filtered,
            p_ee_m=p,
            v_ee_m_s=v,
            phase=PHASES.index(self.phase),
        )
        self.log.append(
            "command",
            time_s=state.time,
            a_des_m_s2=a_des,
            a_cmd_m_s2=a_cmd,
            tau_requested_Nm=tau_req,
            tau_sent_Nm=tau_sent,
            interventions=bits,
        )
        events = self.safety.events
        for ev in events[self._n_safety_events :]:
            self.log.event(ev.time_s, f"safety:{ev.kind}", ev.detail)
        self._n_safety_events = len(events)

    def _set_phase(self, phase: str, t_s: float, detail: str = "") -> None:
        self.phase = phase
        self.log.event(t_s, f"phase:{phase}", detail)

    # -- reward readings ------------------------------------------------------------------------
    def _read_reward(self, now_s: float) -> RewardSample | None:
        """The newest reward reading, or None while the readings are missing (stale, link down);
        missing for longer than ``stale_reward_s`` is a sensor fault."""
        try:
            sample = self.rig.board.read_reward()
        except DeviceError as exc:
            self._reward_error = f"{type(exc).__name__}: {exc}"
            if self._reward_fault_since is None:
                self._reward_fault_since = now_s
                self.log.event(now_s, "reward:error", self._reward_error)
            missing_s = now_s - self._reward_fault_since
            if missing_s > self.cfg.stale_reward_s:
                raise TrialAbortError(
                    "sensor_fault",
                    f"reward sensor: readings missing for {missing_s:.3f} s (limit {self.cfg.stale_reward_s} s): "
                    f"{self._reward_error}",
                ) from exc
            return None
        if self._reward_fault_since is not None:
            gap_s = now_s - self._reward_fault_since
            self.log.event(now_s, "reward:restored", f"after {gap_s:.3f} s without readings")
        self._reward_fault_since = None
        self._last_reward = sample
        self.log.append(
            "reward",
            time_s=now_s,
            board_time_s=sample.time,
            seq=sample.seq,
            cap_angle_rad=sample.cap_angle_rad,
            dial_angle_rad=sample.dial_angle_rad,
            breaker_volts=sample.breaker_volts,
            breaker_on=sample.breaker_on,
            value=reward_progress(self.spec.task, sample),
            success=is_success(self.spec.task, sample),
        )
        return sample

    def _unless_missing(self, abort: TrialAbortError) -> TrialAbortError:
        """``abort``, or a sensor fault if the reward readings are missing now (the phase ended
        without a reading to judge it by)."""
        since = self._reward_fault_since
        if since is None or self._last_state is None:
            return abort
        missing_s = self._last_state.time - since
        return TrialAbortError(
            "sensor_fault",
            f"reward sensor: readings missing for the last {missing_s:.3f} s when the phase ended ({abort.cause}): "
            f"{self._reward_error}",
        )

    # -- paths, holds and braking ---------------------------------------------------------------
    def _path(self, start: FloatArray, end: FloatArray, duration_s: float, extra_s: float = 0.0) -> RobotState:
        """Track a minimum-jerk path from ``start`` to ``end`` [m], then hold ``extra_s``."""
        assert self._last_state is not None
        t0 = self._last_state.time
        kp, kd = self.cfg.kp_per_s2, self.cfg.kd_per_s

        def accel(state: RobotState, dyn: ArmDynamics, p: FloatArray, v: FloatArray) -> FloatArray:
            p_ref, v_ref, a_ref = min_jerk(start, end, duration_s, state.time - t0)
            return a_ref + kp * (p_ref - p) + kd * (v_ref - v)

        state = self._last_state
        for _ in range(round((duration_s + extra_s) / self.dt)):
            state, _, _ = self._tick(accel)
        return state

    def _hold(self, p_hold: FloatArray) -> AccelFn:
        kp, kd = self.cfg.kp_per_s2, self.cfg.kd_per_s
        return lambda state, dyn, p, v: kp * (p_hold - p) - kd * v

    def _brake(self, max_recoveries: int = 3) -> None:
        """Brake (joint damping, rate-limited, through the safety layer) until at rest; an arm
        error while braking (e.g. a reflex again, still in contact) is recovered and braking
        goes on, at most ``max_recoveries`` times."""
        arm = self.rig.arm
        state = self._read()
        recoveries = 0
        for _ in range(round(self.cfg.brake_s / self.dt)):
            try:
                arm.write_torque(self.safety.brake(state))
            except ArmError as exc:
                if recoveries >= max_recoveries:
                    raise
                recoveries += 1
                self.log.event(state.time, "arm:error_while_braking", f"{exc}")
                arm.recover()
            state = self._read()
            if float(np.abs(state.dq).max()) < 0.01 and float(np.abs(state.tau_J_d).max()) < 1.0:
                break
        # Hand over smoothly: the next controller starts from the last braking command.
        arm.write_torque(self.safety.brake(state))

    def brake_for_interrupt(self) -> None:
        """Stop the arm safely after an interrupt (ignores further interrupts while braking)."""
        self.phase = "brake"
        flag = self.stop
        self.stop = threading.Event()
        try:
            if self.rig.arm.health().ok:
                self._brake()
        except (ArmError, TrialInterruptedError):
            pass
        finally:
            self.stop = flag
