"""Runs the trial protocol (:mod:`pbhw.evaluation.protocol`) for one trial on a connected rig:
the move to the start, the reset check, the policy phase, recovery after a failure, the retract,
and the record; on the sim rig a fresh rig seeded for the trial (what a worker runs).
"""

from __future__ import annotations

import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import asdict
from typing import Any

import numpy as np

from pbhw.control.osc import CartesianAccelerationController
from pbhw.control.realtime import realtime_loop
from pbhw.control.safety import INTERVENTIONS
from pbhw.errors import ArmError, DeviceError, PbhwError
from pbhw.evaluation.device_report import board_report, device_counters, log_fault_windows
from pbhw.evaluation.metrics import TrialOutcome, max_abs_acceleration
from pbhw.evaluation.protocol import (
    PHASES,
    TrialAbortError,
    TrialInterruptedError,
    TrialRecord,
    TrialSpec,
    start_position,
)
from pbhw.evaluation.trial_io import TrialIO, constant_accel
from pbhw.evaluation.trial_log import TrialLogWriter
from pbhw.policy.interface import Policy, PolicyContext, load_policy
from pbhw.rig import Rig
from pbhw.samples import FloatArray, RobotMode
from pbhw.sensing.blending_state import ENTRIES, SIZES, AblationMask, BlendingState, Entry
from pbhw.tasks import is_reset, is_success, reward_progress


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


class TrialRunner(TrialIO):
    """Runs the protocol for one trial on a connected rig (see :mod:`pbhw.evaluation.protocol`);
    the ticks, reward readings, paths and braking are :class:`TrialIO`'s.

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
        self.policy = policy
        self.prompt = prompt
        self.mask = AblationMask.parse(spec.ablation)
        log = TrialLogWriter(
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
        super().__init__(rig, spec, log, stop)
        self._q_posture = np.zeros(7)
        self._R_ref = np.eye(3)
        self._sensing: Any = None

    # -- phases --------------------------------------------------------------------------------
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
            TrialAbortError("reset_failed", f"the reward sensor never read the reset state (last reading {value})")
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
                raise TrialAbortError("sensor_fault", f"sensing set-up: {type(exc).__name__}: {exc}") from exc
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
            state, _, _ = self._tick(constant_accel(a_des))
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
                raise self._unless_missing(TrialAbortError("timeout", f"no held success within {cfg.time_limit_s} s"))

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
                except TrialAbortError as abort:
                    cause, detail = abort.cause, abort.detail
                    duration = 0.0 if t_policy is None else self._last_state.time - t_policy
                    self.log.event(self._last_state.time, f"fail:{cause}", detail)
                    if cause not in ("timeout", "reset_failed"):
                        unrecovered = self._try_recover(cause)
                if not unrecovered:
                    try:
                        self._retract()
                    except TrialAbortError as abort:  # a failure while retracting: recover, note it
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
        path = self.log.close(**self._record_attrs(outcome, detail, sim0, unrecovered))
        return TrialRecord(
            spec.key, outcome, detail, str(path), time.perf_counter() - wall0, self._last_state.time - sim0,
            arm_recovered=not unrecovered,
        )  # fmt: skip

    def _record_attrs(self, outcome: TrialOutcome, detail: str, sim0: float, unrecovered: str) -> dict[str, Any]:
        """The attrs the trial's log closes with: the outcome, the safety, board, device and
        sensing counters, the injected faults (their windows go to the events); ``sim0`` is the
        rig time [s] the trial started at, ``unrecovered`` why the arm is not back ('' if it is)."""
        assert self._last_state is not None
        return {
            "success": outcome.success,
            "cause": outcome.cause,
            "cause_detail": detail,
            "duration_s": float(outcome.duration_s),
            "max_accel_m_s2": outcome.max_accel_m_s2.tolist(),
            "safety_counts": dict(self.safety.counts),
            "sim_s": float(self._last_state.time - sim0),
            "board_counters": board_report(self.rig, self.log),
            "faults": log_fault_windows(self.rig, self.log, sim0, self._last_state.time),
            "device_counters": device_counters(self.rig),
            "sensing_counters": {} if self._sensing is None else asdict(self._sensing.counters),
            "calibration_filled": [] if self._sensing is None else list(self._sensing.calibration_filled),
            "arm_recovered": not unrecovered,
        }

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
