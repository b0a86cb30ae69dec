"""The evaluation trial protocol: one trial, the same code on the sim and the bench rig.

1. **start**: the fingertip start drawn uniformly in the start cube, seeded by (run seed,
   trial index) only: every method and worker sees the same starts;
2. **move** there along a minimum-jerk path (OSC through the safety layer), then settle;
3. **reset check** on the reward sensor (cap and dial below 10 deg, breaker off);
4. **policy**: s_t at the policy rate, masked by the ablation; success is the task's rule on
   the reward readings (:mod:`pbhw.tasks`), held for ``success_hold_s``, or the trial ends at
   ``time_limit_s``;
5. **retract**, and 6. **record**: the trial log closed durably with the outcome.

Missing reward readings are waited out for ``stale_reward_s`` (a success hold restarts); a
longer gap is a ``sensor_fault``. A reflex, an arm error or a safety stop ends the trial as a
failure with its cause; the arm is recovered and retracted so the run goes on. An interrupt
brakes the arm and raises :class:`TrialInterruptedError` without writing the log. In full:
docs/evaluation_runs.md, "One trial".
"""

from __future__ import annotations

import dataclasses
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from pbhw.config import check, param
from pbhw.control.kinematics import ArmDynamics
from pbhw.control.osc import CartesianAccelerationController
from pbhw.control.realtime import realtime_loop
from pbhw.control.safety import INTERVENTIONS, SafetyLayer
from pbhw.control.trajectory import min_jerk
from pbhw.control.workspace import sample_in_cube
from pbhw.errors import ArmError, ConfigError, DeviceError, PbhwError, ReflexError
from pbhw.evaluation.metrics import TrialOutcome, max_abs_acceleration
from pbhw.evaluation.trial_log import TrialLogWriter
from pbhw.policy.interface import Policy, PolicyContext, load_policy
from pbhw.rig import Rig
from pbhw.rig_config import FaultConfig
from pbhw.samples import FloatArray, RewardSample, RobotMode, RobotState
from pbhw.sensing.blending_state import ENTRIES, SIZES, AblationMask, BlendingState, Entry
from pbhw.tasks import is_reset, is_success, reward_progress

PHASES = ("move", "reset", "policy", "recover", "retract", "brake")
CAUSES = ("", "reflex", "arm_error", "safety_stop", "sensor_fault", "timeout", "reset_failed")


class TrialInterruptedError(PbhwError):
    """The trial was stopped by an interrupt (Ctrl-C); the arm was braked; nothing recorded."""


class _TrialAbortError(Exception):
    """Ends the trial as a failure (internal)."""

    def __init__(self, cause: str, detail: str) -> None:
        super().__init__(f"{cause}: {detail}")
        self.cause = cause
        self.detail = detail


@dataclass(frozen=True)
class ProtocolConfig:
    """Timing and motion parameters of the protocol (times in [s], lengths in [m]), validated on
    construction: a value out of its range (NaN included) is a ConfigError naming the field
    (``protocol.time_limit_s``) and the range.

    Attributes:
        policy_period_s: Period of sensing + policy steps (the torque loop runs every tick).
        time_limit_s: Policy phase time limit.
        success_hold_s: How long the success rule must hold on the reward readings.
        move_speed_m_s: Peak speed of the move to the start (sets the min-jerk duration).
        min_move_s: Shortest move duration.
        settle_s: Hold at the start before the reset check.
        retract_m: Lift after the policy phase.
        retract_s: Duration of the lift.
        reset_timeout_s: Bench: how long to wait for the operator to reset the object.
        stale_reward_s: How long the reward readings may be missing (stale, or the link down
            while the driver reconnects) before it is a sensor fault; long enough for a board
            to boot or a cable to be re-plugged, short against a trial.
        brake_s: Longest braking phase.
        kp_per_s2, kd_per_s: Path-tracking gains of the move and retract phases.
    """

    policy_period_s: float = param(0.01, bounds=(0.001, 1.0))
    time_limit_s: float = param(10.0, bounds=(0.01, 3600.0))
    success_hold_s: float = param(0.5, bounds=(0.0, 60.0))
    move_speed_m_s: float = param(0.25, bounds=(0.01, 1.0))
    min_move_s: float = param(1.0, bounds=(0.1, 60.0))
    settle_s: float = param(0.2, bounds=(0.0, 10.0))
    retract_m: float = param(0.05, bounds=(0.0, 0.3))
    retract_s: float = param(0.5, bounds=(0.05, 10.0))
    reset_timeout_s: float = param(120.0, bounds=(1.0, 3600.0))
    stale_reward_s: float = param(1.0, bounds=(0.01, 60.0))
    brake_s: float = param(1.0, bounds=(0.01, 10.0))
    kp_per_s2: float = param(100.0, bounds=(0.0, 1e4))
    kd_per_s: float = param(20.0, bounds=(0.0, 1e3))

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(f"protocol.{f.name}", f"expected a number, got {value!r}")
        check(self, "protocol")


@dataclass(frozen=True)
class TrialSpec:
    """Everything that defines one trial (picklable: it is what a worker receives).

    Attributes:
        task, method, ablation: The group the trial belongs to (ablation as a mask string).
        index: Trial index within the group.
        run_seed: The run's seed; the trial's seeds derive from (run_seed, index).
        rig: ``"sim"``, ``"bench"`` or a rig config file.
        log_path: The trial's HDF5 log.
        protocol: Protocol parameters.
        faults: Mock faults injected into this trial only (sim; times from the trial start).
        policies_dir: Where trained policy artifacts live (None: the shipped ones).
        calibration_dir: Camera calibrations (None: sim writes ground-truth ones to a temp dir).
        run_fingerprint: The fingerprint of the run the trial belongs to (written into its log,
            so a resumed run recognises a log of another run).
    """

    task: str
    method: str
    ablation: str
    index: int
    run_seed: int
    rig: str
    log_path: str
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    faults: tuple[FaultConfig, ...] = ()
    policies_dir: str | None = None
    calibration_dir: str | None = None
    run_fingerprint: str = ""

    @property
    def trial_seed(self) -> int:
        """The trial's seed (rig noise, policy), from (run_seed, index) only."""
        return trial_seed(self.run_seed, self.index)

    @property
    def key(self) -> str:
        return trial_key(self.task, self.method, self.ablation, self.index)


@dataclass(frozen=True)
class TrialRecord:
    """What a finished trial returns (and its log's attrs hold).

    Attributes:
        key: ``task/method/ablation/index``.
        outcome: Success, duration [s], max |acceleration| per axis [m/s^2], cause.
        detail: Human-readable detail of the cause.
        log_path: The written log.
        wall_s: Wall-clock time the trial took [s].
        sim_s: Rig time the trial took [s].
        arm_recovered: False when the arm could not be recovered after the failure (it kept
            faulting while braking): the trial is recorded as failed; a sim run goes on with
            the next trial's fresh rig, a bench run stops for the operator.
    """

    key: str
    outcome: TrialOutcome
    detail: str
    log_path: str
    wall_s: float
    sim_s: float
    arm_recovered: bool = True


def trial_seed(run_seed: int, index: int) -> int:
    """A 63-bit seed from the run seed and the trial index."""
    return int(np.random.SeedSequence([run_seed, index]).generate_state(1, np.uint64)[0] >> np.uint64(1))


def trial_key(task: str, method: str, ablation: str, index: int) -> str:
    return f"{task}/{method}/{ablation}/{index}"


def start_position(center_m: FloatArray, size_m: float, run_seed: int, index: int) -> FloatArray:
    """The trial's start position (3,) [m], uniform in the cube, from (run_seed, index)."""
    rng = np.random.default_rng(np.random.SeedSequence([run_seed, index, 0x5747]))
    return sample_in_cube(np.asarray(center_m, dtype=float), size_m, rng)[0]


def mask_state(s_t: BlendingState, mask: AblationMask) -> BlendingState:
    """s_t with the entries ``mask`` removes zeroed and invalid (and the object estimates the
    removed distance entries derive from set to None)."""
    if mask.enabled == frozenset(ENTRIES):
        return s_t
    entries = {
        name: e if name in mask.enabled else Entry(np.zeros(SIZES[name]), float("inf"), False)
        for name, e in s_t.entries.items()
    }
    return BlendingState(
        time_s=s_t.time_s,
        entries=entries,
        g_obj_f_m=s_t.g_obj_f_m if "d_f" in mask.enabled else None,
        g_obj_n_m=s_t.g_obj_n_m if "d_n" in mask.enabled else None,
        p_ee_m=s_t.p_ee_m,
    )


AccelFn = Callable[[RobotState, ArmDynamics, FloatArray, FloatArray], FloatArray]
"""(state, dynamics, p_EE [m], v_EE [m/s]) -> desired acceleration (3,) [m/s^2]."""


def _constant(a_m_s2: FloatArray) -> AccelFn:
    """An AccelFn that commands ``a_m_s2`` (held between policy steps)."""

    def accel(state: RobotState, dyn: ArmDynamics, p: FloatArray, v: FloatArray) -> FloatArray:
        return a_m_s2

    return accel


class TrialRunner:
    """Runs the protocol for one trial on a connected rig (see the module docstring).

    Args:
        rig: The connected rig.
        spec: The trial.
        policy: The policy (already checked against the task).
        stop: Set to interrupt (Ctrl-C); checked every tick.
        prompt: Bench: shows the operator a message (reset the object).
    """

    def __init__(
        self,
        rig: Rig,
        spec: TrialSpec,
        policy: Policy,
        stop: threading.Event | None = None,
        prompt: Callable[[str], None] = print,
    ) -> None:
        self.rig = rig
        self.spec = spec
        self.policy = policy
        self.stop = stop or threading.Event()
        self.prompt = prompt
        self.cfg = spec.protocol
        self.mask = AblationMask.parse(spec.ablation)
        self.kin = rig.kinematics
        self.safety = SafetyLayer(rig.config.safety, rig.kinematics)
        self.dt = rig.arm.control_period_s
        self.phase = "move"
        self.log = TrialLogWriter(
            spec.log_path,
            {
                "task": spec.task,
                "method": spec.method,
                "ablation": spec.ablation,
                "trial": spec.index,
                "seed": spec.run_seed,
                "trial_seed": spec.trial_seed,
                "rig": spec.rig,
                "run_fingerprint": spec.run_fingerprint,
                "config_json": asdict(rig.config),
                "protocol": asdict(spec.protocol),
                "primitives": list(policy.primitives),
                "interventions": list(INTERVENTIONS),
                "entries": list(ENTRIES),
            },
        )
        self._n_safety_events = 0
        self._ctrl: CartesianAccelerationController | None = None
        self._last_state: RobotState | None = None
        self._reward_fault_since: float | None = None
        self._reward_error = ""
        self._last_reward: RewardSample | None = None
        self._q_posture = np.zeros(7)
        self._R_ref = np.eye(3)
        self._sensing: Any = None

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
            raise _TrialAbortError("safety_stop", self.safety.stop_cause)
        return state, p, v

    def _arm_abort(self, exc: ArmError | None, state: RobotState) -> _TrialAbortError:
        err = exc if exc is not None else getattr(self.rig.arm, "error", None)
        name = getattr(err, "franka_error", state.last_error or "arm_error")
        cause = "reflex" if isinstance(err, ReflexError) or "reflex" in str(name) else "arm_error"
        return _TrialAbortError(cause, f"{name}: {err}" if err is not None else str(name))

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

    # -- phases --------------------------------------------------------------------------------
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
                raise _TrialAbortError(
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

    def _ensure_reset(self, p_hold: FloatArray) -> None:
        """Step 3: the reward sensor must read the reset state."""
        assert self._last_state is not None
        task = self.spec.task
        every = max(1, round(self.rig.board.sample_period_s / self.dt))
        sample = None
        for _ in range(3 * every):  # a fresh reading first
            state, _, _ = self._tick(self._hold(p_hold))
            sample = self._read_reward(state.time) or sample
        if sample is not None and is_reset(task, sample):
            return
        world = self.rig.world
        if world is not None:
            self.log.event(self._last_state.time, "reset:sim", "object reset through the simulator")
            world.reset(self._last_state.q)
            self.safety.reset()
        else:
            self.prompt(f"[pbhw eval] trial {self.spec.key}: put the {task} object in its reset state")
        deadline = self._last_state.time + (0.5 if world is not None else self.cfg.reset_timeout_s)
        n = 0
        while self._last_state.time < deadline:
            state, _, _ = self._tick(self._hold(p_hold))
            n += 1
            if n % every == 0:
                sample = self._read_reward(state.time) or sample
                if sample is not None and is_reset(task, sample) and n >= 3 * every:
                    self.log.event(state.time, "reset:ok", f"reading {reward_progress(task, sample):.3f}")
                    return
        value = "none" if sample is None else f"{reward_progress(task, sample):.3f}"
        raise self._unless_missing(
            _TrialAbortError("reset_failed", f"the reward sensor never read the reset state (last reading {value})")
        )

    def _unless_missing(self, abort: _TrialAbortError) -> _TrialAbortError:
        """``abort``, or a sensor fault if the reward readings are missing now (the phase ended
        without a reading to judge it by)."""
        since = self._reward_fault_since
        if since is None or self._last_state is None:
            return abort
        missing_s = self._last_state.time - since
        return _TrialAbortError(
            "sensor_fault",
            f"reward sensor: readings missing for the last {missing_s:.3f} s when the phase ended ({abort.cause}): "
            f"{self._reward_error}",
        )

    def _policy_phase(self) -> tuple[bool, float, str]:
        """Step 4; returns (success, duration [s], detail)."""
        from pbhw.sensing.pipeline import SensingPipeline

        assert self._last_state is not None
        spec, cfg = self.spec, self.cfg
        with tempfile.TemporaryDirectory(prefix="pbhw-calib-") as tmp:
            try:
                sensing = SensingPipeline(self.rig, spec.calibration_dir or tmp)
                self._sensing = sensing
            except DeviceError as exc:  # e.g. the board did not acknowledge its LED pattern (reset, cable out)
                raise _TrialAbortError("sensor_fault", f"sensing set-up: {type(exc).__name__}: {exc}") from exc
        for name in sensing.calibration_filled:
            where = spec.calibration_dir or "the trial's own folder (no --calibration)"
            self.log.event(self._last_state.time, "calibration:filled", f"{name}: simulator ground truth, in {where}")
        policy_every = max(1, round(cfg.policy_period_s / self.dt))
        reward_every = max(1, round(self.rig.board.sample_period_s / self.dt))
        self.policy.reset(
            PolicyContext(spec.task, spec.index, spec.trial_seed, self.mask, period_s=policy_every * self.dt)
        )
        n_ratios = len(self.policy.primitives)
        t0 = self._last_state.time
        a_des = np.zeros(3)
        success_since: float | None = None
        n = 0
        while True:
            if n % policy_every == 0:
                s_t = mask_state(sensing.update(self._last_state), self.mask)
                action = self.policy.act(self._last_state, s_t)
                a_des = np.asarray(action.a_des_m_s2, dtype=float)
                if a_des.shape != (3,) or not np.isfinite(a_des).all():
                    raise PbhwError(f"policy {self.policy.name} returned an invalid acceleration {a_des!r}")
                ratios = np.array([action.ratios.get(k, np.nan) for k in self.policy.primitives], dtype=float)
                self.log.append(
                    "policy",
                    time_s=self._last_state.time,
                    s_t=s_t.vector(),
                    ratios=ratios if n_ratios else np.zeros(0),
                    a_des_m_s2=a_des,
                )
            state, _, _ = self._tick(_constant(a_des))
            n += 1
            now = state.time
            if n % reward_every == 0:
                sample = self._read_reward(now)
                if sample is None and success_since is not None:
                    self.log.event(now, "success:lost", "reward readings missing")
                    success_since = None
                if sample is not None:
                    if is_success(spec.task, sample):
                        if success_since is None:
                            success_since = now
                            self.log.event(now, "success:reached", f"reading {reward_progress(spec.task, sample):.3f}")
                        if now - success_since >= cfg.success_hold_s:
                            self.log.event(now, "success:held", f"{cfg.success_hold_s} s")
                            return True, success_since - t0, "success held"
                    elif success_since is not None:
                        self.log.event(now, "success:lost", f"reading {reward_progress(spec.task, sample):.3f}")
                        success_since = None
            if now - t0 >= cfg.time_limit_s:
                raise self._unless_missing(_TrialAbortError("timeout", f"no held success within {cfg.time_limit_s} s"))

    def _recover(self, cause: str) -> None:
        """After a failure: recover the arm, brake to rest, clear the safety stop."""
        assert self._last_state is not None
        self._set_phase("recover", self._last_state.time, cause)
        arm = self.rig.arm
        if arm.health().detail.startswith("stopped") or self._last_state.robot_mode == RobotMode.REFLEX:
            arm.recover()
            self.log.event(self._last_state.time, "arm:recovered", "")
        self._brake()
        self.safety.reset()
        board = self.rig.board
        if cause == "sensor_fault" and not board.health().ok and getattr(board, "auto_reconnect", False):
            # The driver re-establishes the link itself (cable back, board booted); closing it would lose that.
            self.log.event(self._last_state.time, "board:reconnecting", board.health().detail)
        elif cause == "sensor_fault" and not board.health().ok:
            try:
                self.rig.board.close()
                self.rig.board.connect()
                self.log.event(self._last_state.time, "board:reconnected", "")
            except DeviceError as exc:
                self.log.event(self._last_state.time, "board:reconnect_failed", str(exc))

    def _try_recover(self, cause: str) -> str:
        """:meth:`_recover`; '' when the arm is back, else why it is not (the trial is then
        recorded as failed, with no retract)."""
        assert self._last_state is not None
        try:
            self._recover(cause)
        except ArmError as exc:
            self.log.event(self._last_state.time, "arm:unrecovered", str(exc))
            return str(exc)
        return ""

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

    def _retract(self) -> None:
        assert self._last_state is not None
        state = self._last_state
        self._set_phase("retract", state.time)
        self._ctrl = CartesianAccelerationController(
            self.kin, self.rig.config.control, q_posture_rad=self._q_posture, R_ref=self._R_ref
        )
        p = state.O_T_EE[:3, 3].copy()
        self._path(p, p + np.array([0.0, 0.0, self.cfg.retract_m]), self.cfg.retract_s)

    # -- the trial -------------------------------------------------------------------------------
    def run(self) -> TrialRecord:
        """Run the trial and write its log; raises :class:`TrialInterruptedError` on interrupt."""
        wall0 = time.perf_counter()
        spec, cfg, arm = self.spec, self.cfg, self.rig.arm
        state = arm.read_state()
        self._last_state = state
        sim0 = state.time
        self._q_posture = state.q.copy()
        self._R_ref = state.O_T_EE[:3, :3].copy()
        self._ctrl = CartesianAccelerationController(
            self.kin, self.rig.config.control, q_posture_rad=self._q_posture, R_ref=self._R_ref
        )
        arm.write_torque(state.tau_J_d)
        conf = self.rig.config
        start = start_position(np.array(conf.start_cube_center_m), conf.start_cube_size_m, spec.run_seed, spec.index)
        self.log.attrs["start_m"] = start.tolist()
        success, duration, cause, detail = False, 0.0, "", ""
        t_policy: float | None = None
        unrecovered = ""
        try:
            with realtime_loop():
                try:
                    p0 = state.O_T_EE[:3, 3].copy()
                    self._set_phase("move", state.time, f"to {np.round(start, 4).tolist()}")
                    move_s = max(cfg.min_move_s, 1.875 * float(np.linalg.norm(start - p0)) / cfg.move_speed_m_s)
                    self._path(p0, start, move_s, cfg.settle_s)
                    self._set_phase("reset", self._last_state.time)
                    self._ensure_reset(start)
                    t_policy = self._last_state.time
                    self._set_phase("policy", t_policy, spec.method)
                    success, duration, detail = self._policy_phase()
                except _TrialAbortError as abort:
                    cause, detail = abort.cause, abort.detail
                    duration = 0.0 if t_policy is None else self._last_state.time - t_policy
                    self.log.event(self._last_state.time, f"fail:{cause}", detail)
                    if cause not in ("timeout", "reset_failed"):
                        unrecovered = self._try_recover(cause)
                if not unrecovered:
                    try:
                        self._retract()
                    except _TrialAbortError as abort:  # a failure while retracting: recover, note it
                        self.log.event(self._last_state.time, f"retract:{abort.cause}", abort.detail)
                        unrecovered = self._try_recover(abort.cause)
        except TrialInterruptedError:
            self.brake_for_interrupt()
            self.log.discard()
            raise
        except BaseException:
            self.brake_for_interrupt()
            self.log.discard()
            raise
        if unrecovered:
            detail = f"{detail}; the arm could not be recovered: {unrecovered}" if detail else unrecovered
            cause = cause or "arm_error"
            success = False
        outcome = TrialOutcome(success, duration, self._max_accel(t_policy), cause)
        record_attrs: dict[str, Any] = {
            "success": success,
            "cause": cause,
            "cause_detail": detail,
            "duration_s": float(duration),
            "max_accel_m_s2": outcome.max_accel_m_s2.tolist(),
            "safety_counts": dict(self.safety.counts),
            "sim_s": float(self._last_state.time - sim0),
            "board_counters": self._board_report(),
            "faults": self._log_faults(sim0, self._last_state.time),
            "device_counters": self._device_counters(),
            "sensing_counters": {} if self._sensing is None else asdict(self._sensing.counters),
            "calibration_filled": [] if self._sensing is None else list(self._sensing.calibration_filled),
            "arm_recovered": not unrecovered,
        }
        path = self.log.close(**record_attrs)
        return TrialRecord(
            spec.key, outcome, detail, str(path), time.perf_counter() - wall0, self._last_state.time - sim0,
            arm_recovered=not unrecovered,
        )  # fmt: skip

    def _log_faults(self, t0_s: float, t1_s: float) -> list[dict[str, Any]]:
        """Every injected fault's window within the trial [t0_s, t1_s] (rig time) as
        ``fault:start`` / ``fault:end`` events; returns the faults' settings (for the attrs)."""
        faults = self.rig.config.faults
        for f in faults:
            what = f"{f.device}:{f.kind} probability {f.probability}" + (
                f" delay {f.delay_s} s" if f.kind == "late" else ""
            )
            end_s = f.start_s + f.duration_s
            if f.start_s <= t1_s:
                self.log.event(max(t0_s, f.start_s), "fault:start", what)
            if end_s <= t1_s:
                self.log.event(end_s, "fault:end", what)
        return [asdict(f) for f in faults]

    def _device_counters(self) -> dict[str, dict[str, int]]:
        """Each camera's and the arm's counters now (frames, dropped, frozen, ...), by device."""
        out: dict[str, dict[str, int]] = {}
        for name in ("arm", "finger_camera", "fixed_camera"):
            try:
                counters = getattr(self.rig, name).health().counters
            except DeviceError:
                continue
            out[name] = {k: int(v) for k, v in counters.items()}
        return out

    def _board_report(self) -> dict[str, int]:
        """The board's counters now; a driver's link outages (``outages()``) go to the events."""
        board = self.rig.board
        try:
            counters = board.health().counters
        except DeviceError:
            return {}
        outages = getattr(board, "outages", None)
        for o in outages() if callable(outages) else ():
            back = "not yet" if o.end_s is None else f"at {o.end_s:.3f} s"
            self.log.event(o.start_s, "board:outage", f"{o.reason}; readings back {back}")
        return {k: int(v) for k, v in counters.items()}

    def _max_accel(self, t_policy: float | None) -> FloatArray:
        """Max |EE acceleration| per axis [m/s^2] over the policy phase (zeros if too short)."""
        robot = self.log._streams.get("robot")
        if robot is None or t_policy is None:
            return np.zeros(3)
        phase = np.asarray(robot["phase"])
        v = np.asarray(robot["v_ee_m_s"])[phase == PHASES.index("policy")]
        if len(v) < 3:
            return np.zeros(3)
        return max_abs_acceleration(v, self.dt)


def run_trial(rig: Rig, spec: TrialSpec, policy: Policy | None = None, stop: threading.Event | None = None,
              prompt: Callable[[str], None] = print) -> TrialRecord:  # fmt: skip
    """Run one trial on a connected rig (bench: the run's rig; sim: a fresh rig per trial)."""
    if policy is None:
        policy = load_policy(spec.method, spec.task, spec.policies_dir)
    return TrialRunner(rig, spec, policy, stop, prompt).run()


def run_sim_trial(spec: TrialSpec, stop: threading.Event | None = None) -> TrialRecord:
    """One trial on a fresh sim rig seeded for it (what a worker process runs)."""
    from pbhw.rig import open_rig, resolve_config

    config = resolve_config(spec.rig, task=spec.task, seed=spec.trial_seed)
    if config.kind != "sim":
        raise PbhwError(f"run_sim_trial needs a sim rig, got {config.kind!r}")
    if spec.faults:
        config = config.replace(faults=tuple(config.faults) + tuple(spec.faults))
    policy = load_policy(spec.method, spec.task, spec.policies_dir)
    with open_rig(config=config) as rig:
        return run_trial(rig, spec, policy, stop)
