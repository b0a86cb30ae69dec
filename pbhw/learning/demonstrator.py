"""Demonstration recorder: an operator moves the arm through a task while every control tick
the end-effector motion and the blending-state features are recorded and segmented into the
skills reach → adjust → contact → final skill (paper section III-E).

Two operators drive :func:`record_demonstration`, which uses only the arm's interface and sends
every torque through the safety layer: :class:`FreeDriveOperator` (bench: zero torque, the
person guides the arm; skill boundaries marked or found by :func:`segment_by_features`) and
:class:`ScriptedOperator` (sim: minimum-jerk phases with seeded variation through the OSC).
Each demonstration is a trial-log HDF5 file (``method="demonstration"``) with the robot's
motion, the commanded and the contact-equivalent accelerations, every s_t entry and the reward
progress per tick; :func:`load_demonstration` reads it back and
:meth:`RecordedDemonstration.skill_demonstration` cuts one skill out for regression. The
regression target is the commanded acceleration, not the measured one (in contact the arm does
not move while the command presses). The file layout and why: docs/training.md.
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np

from pbhw.control.osc import CartesianAccelerationController
from pbhw.control.realtime import realtime_loop
from pbhw.control.safety import SafetyLayer
from pbhw.control.trajectory import min_jerk_profile
from pbhw.control.workspace import R_O_EE_DOWN, start_configuration
from pbhw.errors import ConfigError, PbhwError
from pbhw.evaluation.trial_log import TrialLogWriter, read_trial
from pbhw.policy.demonstration import Demonstration
from pbhw.rig import Rig, open_rig
from pbhw.samples import FloatArray, RobotState
from pbhw.sensing.blending_state import ENTRIES, SIZES, BlendingState
from pbhw.sensing.pipeline import SensingPipeline
from pbhw.tasks import SUCCESS_THRESHOLD, reward_progress, task_skills

NO_SKILL = -1

ActionKind = Literal["commanded", "measured", "equivalent", "press"]
"""Which acceleration a demonstration's regression target is (:meth:`RecordedDemonstration.action`)."""


# --------------------------------------------------------------------------------- success


class SuccessMonitor:
    """Success from the reward sensor: progress above the task's threshold continuously for
    ``hold_s`` [s] (sensor time). Read errors leave the state unchanged (counted)."""

    def __init__(self, task: str, hold_s: float = 0.2) -> None:
        self.task = task
        self.threshold = SUCCESS_THRESHOLD[task]
        self.hold_s = hold_s
        self.progress = float("nan")
        self.read_errors = 0
        self._since: float | None = None
        self.succeeded = False
        self.ever_above = False

    def update(self, rig: Rig, now_s: float) -> bool:
        """Poll the board at time ``now_s`` [s]; returns whether success is (still) held."""
        try:
            sample = rig.board.read_reward()
        except PbhwError:
            self.read_errors += 1
            return self.succeeded
        self.progress = reward_progress(self.task, sample)
        if self.progress > self.threshold:
            self.ever_above = True
            if self._since is None:
                self._since = now_s
            if now_s - self._since >= self.hold_s:
                self.succeeded = True
        else:
            self._since = None
            self.succeeded = False
        return self.succeeded


# --------------------------------------------------------------------------------- operators


@dataclass
class Tick:
    """What the recording loop knows at one control tick (handed to the operator).

    Attributes:
        state: The arm's state.
        t_s: Time since the start of the demonstration [s].
        p_m, v_m_s: End-effector position [m] and linear velocity [m/s] (3,), base frame.
        features: The blending state from the sensing pipeline.
        success: Whether the reward sensor reports success (held).
        progress: The reward reading (see :func:`reward_progress`).
    """

    state: RobotState
    t_s: float
    p_m: FloatArray
    v_m_s: FloatArray
    features: BlendingState
    success: bool
    progress: float


@dataclass
class OperatorCommand:
    """An operator's output for one tick.

    Attributes:
        a_des_m_s2: Desired end-effector acceleration (3,) [m/s²] for the OSC, or None for
            free-drive (zero commanded torque).
        skill: Index of the skill being demonstrated (into the task's skills), −1 for none.
        done: The demonstration is over.
    """

    a_des_m_s2: FloatArray | None
    skill: int
    done: bool = False


class Operator(Protocol):
    """Who moves the arm during a demonstration."""

    def command(self, tick: Tick) -> OperatorCommand:
        """The command for this tick."""
        ...


class FreeDriveOperator:
    """Bench: zero commanded torque (the robot compensates gravity), the person guides the arm.

    The person (a key, a pedal) calls :meth:`mark` at each skill boundary and :meth:`finish`
    at the end; without marks the recording is segmented from its features afterwards
    (:func:`segment_by_features`). ``max_duration_s`` ends the recording regardless.
    """

    def __init__(self, max_duration_s: float = 60.0) -> None:
        self.max_duration_s = max_duration_s
        self.skill = NO_SKILL
        self._done = False

    def mark(self, skill: int) -> None:
        """The person says: skill ``skill`` starts now (−1: no skill)."""
        self.skill = int(skill)

    def finish(self) -> None:
        """The person says: the demonstration is over."""
        self._done = True

    def command(self, tick: Tick) -> OperatorCommand:
        return OperatorCommand(None, self.skill, self._done or tick.t_s >= self.max_duration_s)


def _bump(s: float) -> tuple[float, float, float]:
    """64 s³(1 − s)³ (peak 1 at s = ½; zero value, slope and curvature at both ends) and its
    derivatives with respect to s."""
    if s <= 0.0 or s >= 1.0:
        return 0.0, 0.0, 0.0
    u = 1.0 - s
    return 64.0 * s**3 * u**3, 192.0 * s**2 * u**2 * (u - s), 384.0 * s * u * (u * u - 3.0 * s * u + s * s)


@dataclass(frozen=True)
class Segment:
    """A minimum-jerk move p0 → p1 over ``duration_s`` [s] with a bow of ``via_m`` (3,) [m]
    at its middle (a smooth via-point), followed by a pause of ``pause_s`` [s] at p1."""

    p0: FloatArray
    p1: FloatArray
    duration_s: float
    via_m: FloatArray
    pause_s: float = 0.0

    @property
    def total_s(self) -> float:
        return self.duration_s + self.pause_s

    def at(self, t_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Reference position [m], velocity [m/s], acceleration [m/s²] at ``t_s`` into it."""
        T = self.duration_s
        s = min(max(t_s / T, 0.0), 1.0)
        m, dm, ddm = min_jerk_profile(s)
        b, db, ddb = _bump(s)
        d = self.p1 - self.p0
        return (
            self.p0 + m * d + b * self.via_m,
            (dm * d + db * self.via_m) / T,
            (ddm * d + ddb * self.via_m) / T**2,
        )


@dataclass(frozen=True)
class PressScript:
    """How the final skill is worked on one task (press point relative to its contact site).

    Attributes:
        press_offset_m: Press point minus the task's contact site (3,) [m], base frame.
        depth_m: Range of the press travel from the first contact along ``press_dir`` [m].
        duration_s: Range of the press duration [s].
        press_dir: Unit direction of the press (3,), base frame: straight down, or for the
            dial down and towards its shaft, so that the finger stays on the turning fin.
        release_progress: Reward progress at which the press stops and the finger lifts
            (cap: past the snap-open point, so the lid flips open once the finger is clear).
        max_hold_s: Longest wait at full depth for release [s].
        retract_m: Lift after release (3,) [m] (clear of the cap lid's sweep, so it flips fully
            open; off the dial fin's tip outwards, so it is not dragged back).
        retract_s: Duration of the lift [s].
        settle_s: Wait after the lift before the demonstration ends [s] (success must hold).
    """

    press_offset_m: tuple[float, float, float]
    depth_m: tuple[float, float]
    duration_s: tuple[float, float]
    release_progress: float
    press_dir: tuple[float, float, float] = (0.0, 0.0, -1.0)
    release_hold_s: float = 0.05
    max_hold_s: float = 1.5
    retract_m: tuple[float, float, float] = (0.0, 0.0, 0.04)
    retract_s: float = 0.6
    settle_s: float = 0.4

    def __post_init__(self) -> None:
        if abs(float(np.linalg.norm(self.press_dir)) - 1.0) > 1e-9:
            raise ConfigError("press_script.press_dir", f"must be a unit vector, got {self.press_dir}")


PRESS_SCRIPTS: dict[str, PressScript] = {
    # Push tab: press ~1.5-2 cm; the lid snaps open past ~55 deg.
    "open_cap": PressScript(
        (0.0, 0.0, 0.0), (0.018, 0.022), (1.0, 1.4), math.radians(65.0), retract_m=(0.0, 0.0, 0.08), retract_s=0.5
    ),
    # Dial fin: touched where open_cap's transferred reach / adjust / contact put the finger
    # (measured with the shipped open_cap skills: in the time blend's chain 42.5-43.4 mm from
    # the shaft and 7.1-8.2 mm off the fin's centre line towards the panel over six starts; in
    # baseline 1's, seed 7, 43.6 mm and 5 mm), as a person would demonstrate
    # the new final skill on the bench: run the reused skills to the touch, then guide the arm.
    # Fitted on presses from the fin's centre 40 mm out, the contact pixel it meets in the
    # transferred chain lay outside its demonstrations and it stalled at 59 deg (0/8). The press
    # goes down and towards the shaft (a straight-down one slides off the fin's end at ~55 deg)
    # until the finger body meets the knob at 72-83 deg; the release angle is past that, so the
    # operator holds there and the demonstration ends at the end of the hold.
    "turn_dial": PressScript(
        (0.0076, -0.0084, 0.0),
        (0.05, 0.056),
        (1.4, 1.8),
        math.radians(85.0),
        press_dir=(0.0, 0.6, -0.8),
        retract_m=(0.0, -0.03, 0.03),
    ),
    # Breaker rocker front end: press down until it latches on.
    "turn_breaker": PressScript((0.0, 0.0, 0.0), (0.014, 0.018), (0.8, 1.1), 0.5),
}


@dataclass(frozen=True)
class Variation:
    """Human-like variation of the scripted operator (ranges are sampled uniformly per demo).

    Lengths in [m], times in [s], speeds in [m/s], forces in [N], gains in [1/s²] and [1/s].

    The hover point (where reach ends and adjust starts) varies widely, 5.5–14 cm above the
    press point and ±2.5 cm laterally, as a person's does: adjust then learns to come in from
    anywhere around its target, which is what a transferred chain needs (the reach's offset from
    the far target learnt on the cap ends 13 cm above and 3 cm aside the dial's fin). A narrower
    variation left adjust to extrapolate from such a start (figures: docs/experiments.md).
    """

    hover_height_m: tuple[float, float] = (0.055, 0.14)
    hover_lateral_err_m: float = 0.025
    adjust_height_m: tuple[float, float] = (0.013, 0.017)
    adjust_lateral_err_m: float = 0.001
    reach_duration_s: tuple[float, float] = (1.6, 2.4)
    adjust_duration_s: tuple[float, float] = (1.0, 1.5)
    via_reach_m: float = 0.03
    via_adjust_m: float = 0.004
    pause_s: tuple[float, float] = (0.1, 0.35)
    contact_speed_m_s: tuple[float, float] = (0.02, 0.03)
    contact_force_N: tuple[float, float] = (2.5, 3.5)
    contact_timeout_s: float = 3.0
    tremor_m: float = 0.0005
    kp_per_s2: float = 225.0
    kd_per_s: float = 30.0


class ScriptedOperator:
    """The sim's stand-in for the person: reach, adjust, contact, press, retract (see the
    module docstring), every random choice from ``rng``.

    Args:
        task: The task.
        start_m: End-effector position at the start (3,) [m].
        press_point_m: Where the finger presses the part (3,) [m] (the contact site plus the
            task's :class:`PressScript` offset).
        rng: Random generator of this demonstration.
        variation: Ranges of the variation.
    """

    def __init__(
        self,
        task: str,
        start_m: FloatArray,
        press_point_m: FloatArray,
        rng: np.random.Generator,
        variation: Variation | None = None,
    ) -> None:
        self.task = task
        self.skills = task_skills(task)
        self.var = v = variation or Variation()
        self.script = PRESS_SCRIPTS[task]
        self.rng = rng
        u = rng.uniform
        down = np.array([0.0, 0.0, 1.0])
        lateral = np.array([1.0, 1.0, 0.0])
        self.press_point = np.asarray(press_point_m, dtype=float)
        hover = (
            self.press_point + down * u(*v.hover_height_m) + lateral * rng.uniform(-1.0, 1.0, 3) * v.hover_lateral_err_m
        )
        above = (
            self.press_point
            + down * u(*v.adjust_height_m)
            + lateral * rng.uniform(-1.0, 1.0, 3) * v.adjust_lateral_err_m
        )
        self.reach = Segment(
            np.asarray(start_m, dtype=float), hover, u(*v.reach_duration_s),
            rng.normal(0.0, v.via_reach_m, 3) * np.array([1.0, 1.0, 0.5]), u(*v.pause_s),
        )  # fmt: skip
        self.adjust = Segment(hover, above, u(*v.adjust_duration_s), rng.normal(0.0, v.via_adjust_m, 3), u(*v.pause_s))
        self.contact_speed = u(*v.contact_speed_m_s)
        self.contact_force = u(*v.contact_force_N)
        self.press_depth = u(*self.script.depth_m)
        self.press_duration = u(*self.script.duration_s)
        # Tremor: three smooth sinusoids per axis, 1-4 Hz, total amplitude ~tremor_m.
        self._tremor_f = rng.uniform(1.0, 4.0, (3, 3))
        self._tremor_phase = rng.uniform(0.0, 2 * np.pi, (3, 3))
        self._tremor_amp = v.tremor_m / 3.0
        self.phase = "reach"
        self._t_phase = 0.0
        self._contact_ref: FloatArray | None = None
        self._press: Segment | None = None
        self._retract: Segment | None = None
        self._frozen: FloatArray | None = None
        self._released: float | None = None
        self._ref_p = self.reach.p0.copy()
        self.timed_out = False

    def _tremor(self, t: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        w = 2 * np.pi * self._tremor_f
        arg = w * t + self._tremor_phase
        a = self._tremor_amp
        return (
            a * np.sin(arg).sum(axis=1),
            a * (w * np.cos(arg)).sum(axis=1),
            -a * (w**2 * np.sin(arg)).sum(axis=1),
        )

    def _enter(self, phase: str, t: float) -> None:
        self.phase = phase
        self._t_phase = t

    def _pd(self, tick: Tick, ref: tuple[FloatArray, FloatArray, FloatArray]) -> FloatArray:
        p, v, a = ref
        tp, tv, ta = self._tremor(tick.t_s)
        self._ref_p = p
        return np.asarray(a + ta + self.var.kp_per_s2 * (p + tp - tick.p_m) + self.var.kd_per_s * (v + tv - tick.v_m_s))

    def command(self, tick: Tick) -> OperatorCommand:
        t = tick.t_s
        tau = t - self._t_phase
        idx = {name: i for i, name in enumerate(self.skills)}
        final = self.skills[-1]
        if self.phase == "reach":
            if tau >= self.reach.total_s:
                self._enter("adjust", t)
                return self.command(tick)
            return OperatorCommand(self._pd(tick, self.reach.at(tau)), idx["reach"])
        if self.phase == "adjust":
            if tau >= self.adjust.total_s:
                self._enter("contact", t)
                return self.command(tick)
            return OperatorCommand(self._pd(tick, self.adjust.at(tau)), idx["adjust"])
        if self.phase == "contact":
            f = tick.features["f_c"]
            if f.valid and float(np.linalg.norm(f.value)) >= self.contact_force:
                # Touch: the press starts from the reference where it is.
                start = self._ref_p.copy()
                self._press = Segment(
                    start, start + self.press_depth * np.asarray(self.script.press_dir), self.press_duration,
                    np.zeros(3), self.script.max_hold_s,
                )  # fmt: skip
                self._enter(final, t)
                return self.command(tick)
            if tau > self.var.contact_timeout_s:
                self.timed_out = True
                return OperatorCommand(self._pd(tick, (self._ref_p, np.zeros(3), np.zeros(3))), NO_SKILL, True)
            # Descend at the chosen speed, the speed ramped in over 0.2 s (no jerk).
            ramp, ramp_s = 0.2, min(tau / 0.2, 1.0)
            dist = self.contact_speed * (tau - ramp / 2.0) if tau >= ramp else self.contact_speed * tau**2 / (2 * ramp)
            p0 = self.adjust.p1
            ref = (
                p0 - np.array([0.0, 0.0, dist]),
                np.array([0.0, 0.0, -self.contact_speed * ramp_s]),
                np.array([0.0, 0.0, -self.contact_speed / ramp if tau < ramp else 0.0]),
            )
            return OperatorCommand(self._pd(tick, ref), idx["contact"])
        if self.phase == final:
            assert self._press is not None
            if self._released is None and tick.progress > self.script.release_progress:
                self._released = t
            if self._released is not None and t - self._released >= self.script.release_hold_s:
                start = self._ref_p.copy()
                up = np.array(self.script.retract_m)
                self._retract = Segment(start, start + up, self.script.retract_s, np.zeros(3))
                self._enter("retract", t)
                return self.command(tick)
            if tau >= self._press.total_s:
                self.timed_out = True
                return OperatorCommand(self._pd(tick, self._press.at(tau)), NO_SKILL, True)
            if self._frozen is None and self._released is not None:
                # Far enough: stop pushing further; lift after release_hold_s.
                self._frozen = self._ref_p.copy()
            if self._frozen is not None:
                return OperatorCommand(self._pd(tick, (self._frozen, np.zeros(3), np.zeros(3))), idx[final])
            return OperatorCommand(self._pd(tick, self._press.at(tau)), idx[final])
        assert self._retract is not None
        done = tau >= self._retract.total_s + self.script.settle_s
        return OperatorCommand(self._pd(tick, self._retract.at(tau)), NO_SKILL, done)


# --------------------------------------------------------------------------------- recording


@dataclass
class DemoResult:
    """Outcome of one recorded demonstration.

    Attributes:
        path: The HDF5 file.
        success: Reward-sensor success (held) during the demonstration.
        duration_s: Recorded time [s].
        segments: Per skill, the tick range [i0, i1) it spans.
        safety_interventions: Safety-layer intervention ticks by kind (non-zero ones).
        final_progress: Reward reading at the end.
    """

    path: Path
    success: bool
    duration_s: float
    segments: dict[str, tuple[int, int]]
    safety_interventions: dict[str, int]
    final_progress: float


def _segments(skill_idx: FloatArray, skills: Sequence[str]) -> dict[str, tuple[int, int]]:
    """Tick range [i0, i1) of each skill label (first to last tick with that label)."""
    out: dict[str, tuple[int, int]] = {}
    for i, name in enumerate(skills):
        hits = np.flatnonzero(skill_idx == i)
        if hits.size:
            out[name] = (int(hits[0]), int(hits[-1]) + 1)
    return out


def record_demonstration(
    rig: Rig,
    operator: Operator,
    path: str | Path,
    *,
    calibration_dir: str | Path,
    attrs: dict[str, Any] | None = None,
    max_duration_s: float = 30.0,
) -> DemoResult:
    """Run one demonstration on ``rig`` driven by ``operator`` and write it to ``path``.

    Every tick: read the state, update the sensing pipeline, poll the reward sensor, ask the
    operator, turn its acceleration into torque (OSC; zero torque in free-drive), filter it
    through the safety layer, write it, record. Ends when the operator says so or after
    ``max_duration_s`` [s].
    """
    task = rig.config.task
    skills = task_skills(task)
    cfg, arm, kin = rig.config, rig.arm, rig.kinematics
    pipeline = SensingPipeline(rig, calibration_dir)
    safety = SafetyLayer(cfg.safety, kin)
    monitor = SuccessMonitor(task)
    state = arm.read_state()
    ctrl = CartesianAccelerationController(kin, cfg.control, q_posture_rad=state.q, R_ref=R_O_EE_DOWN)
    arm.write_torque(state.tau_J_d)
    log = TrialLogWriter(Path(path), {"task": task, "method": "demonstration", **(attrs or {})})
    t0 = state.time
    n_max = round(max_duration_s / arm.control_period_s)
    skill_log: list[int] = []
    with realtime_loop():
        for _ in range(n_max):
            state = arm.read_state()
            dyn = kin.compute(state.q, state.dq)
            p, v = dyn.O_T_EE[:3, 3].copy(), dyn.J[:3] @ state.dq
            s_t = pipeline.update(state)
            success = monitor.update(rig, state.time)
            tick = Tick(state, state.time - t0, p, v, s_t, success, monitor.progress)
            cmd = operator.command(tick)
            if cmd.a_des_m_s2 is None:
                tau_req = np.zeros_like(state.q)
                a_cmd = np.zeros(3)
            else:
                osc = ctrl.compute(state, cmd.a_des_m_s2, dyn)
                tau_req, a_cmd = osc.tau_Nm, osc.a_cmd_m_s2
            result = safety.filter(state, tau_req, dynamics=dyn)
            arm.write_torque(result.tau_Nm)
            f_c = s_t["f_c"].value
            # Λ⁻¹ f: the acceleration the sensed contact force corresponds to (translation block).
            a_ext = (dyn.J[:3] @ dyn.Minv @ dyn.J[:3].T) @ f_c
            log.append(
                "robot", time_s=state.time, p_ee_m=p, v_ee_m_s=v, q_rad=state.q, dq_rad_s=state.dq,
                tau_sent_Nm=result.tau_Nm, a_cmd_m_s2=a_cmd, a_ext_m_s2=a_ext, skill=cmd.skill,
            )  # fmt: skip
            fields: dict[str, Any] = {}
            for name in ENTRIES:
                fields[name] = s_t[name].value
                fields[f"{name}_valid"] = s_t[name].valid
            nan3 = np.full(3, np.nan)
            fields["g_obj_f_m"] = nan3 if s_t.g_obj_f_m is None else s_t.g_obj_f_m
            fields["g_obj_n_m"] = nan3 if s_t.g_obj_n_m is None else s_t.g_obj_n_m
            log.append("state", **fields)
            log.append("reward", progress=monitor.progress)
            if cmd.skill != (skill_log[-1] if skill_log else NO_SKILL):
                log.event(state.time, "skill", skills[cmd.skill] if cmd.skill >= 0 else "none")
            skill_log.append(cmd.skill)
            if result.stopped:
                log.event(state.time, "safety_stop", safety.stop_cause)
                break
            if cmd.done:
                break
    for ev in safety.events:
        log.event(ev.time_s, f"safety:{ev.kind}", ev.detail)
    segments = _segments(np.asarray(skill_log), skills)
    success = monitor.succeeded  # held at the end of the demonstration
    duration = state.time - t0
    interventions = {k: n for k, n in safety.counts.items() if n}
    out = log.close(
        success=bool(success), duration_s=duration, skills=list(skills),
        segments={k: list(v) for k, v in segments.items()}, safety_interventions=interventions,
        final_progress=monitor.progress, timed_out=bool(getattr(operator, "timed_out", False)),
    )  # fmt: skip
    return DemoResult(out, bool(success), duration, segments, interventions, monitor.progress)


def press_point(rig: Rig) -> FloatArray:
    """Sim: the task's press point (its contact site plus the :class:`PressScript` offset) [m]."""
    from pbhw.sim.ground_truth import site_position_m

    assert rig.world is not None, "the press point from the scene needs the sim rig"
    site = site_position_m(rig.world, rig.world.task.contact_site)
    return np.asarray(site + np.array(PRESS_SCRIPTS[rig.config.task].press_offset_m))


def record_demonstrations(
    task: str,
    n: int = 10,
    seed: int = 0,
    out_dir: str | Path = "out/demonstrations",
    variation: Variation | None = None,
) -> list[DemoResult]:
    """Record ``n`` scripted demonstrations of ``task`` in sim, one file per demonstration
    (``<out_dir>/<task>/demo_<i>.h5``); demonstration i uses rig seed ``seed + i`` and starts
    at a seeded pose in the start cube."""
    out = Path(out_dir) / task
    results = []
    with tempfile.TemporaryDirectory() as calib:
        for i in range(n):
            s = seed + i
            with open_rig("sim", task=task, seed=s) as rig:
                assert rig.world is not None
                rng = np.random.default_rng(np.random.SeedSequence([s, 0xDE70]))
                start, q0 = start_configuration(rig.config, rig.kinematics, rng)
                rig.world.reset(q0)
                op = ScriptedOperator(task, start, press_point(rig), rng, variation)
                results.append(
                    record_demonstration(
                        rig, op, out / f"demo_{i:03d}.h5", calibration_dir=calib,
                        attrs={"trial": i, "seed": s, "operator": "scripted"},
                    )
                )  # fmt: skip
    return results


# --------------------------------------------------------------------------------- reading


@dataclass
class RecordedDemonstration:
    """A demonstration file read back (see the module docstring for the fields and units)."""

    path: Path
    attrs: dict[str, Any]
    robot: dict[str, FloatArray]
    state: dict[str, FloatArray]
    progress: FloatArray
    segments: dict[str, tuple[int, int]] = field(default_factory=dict)

    @property
    def task(self) -> str:
        return str(self.attrs["task"])

    @property
    def success(self) -> bool:
        return bool(self.attrs["success"])

    @property
    def period_s(self) -> float:
        """Control period of the recording [s]."""
        return float(np.median(np.diff(self.robot["time_s"])))

    def action(self, kind: ActionKind = "commanded") -> FloatArray:
        """The acceleration to imitate (N, 3) [m/s²]:

        * ``"commanded"``: the operator's command (sim only);
        * ``"measured"``: the measured ÿ (the recorded velocity differentiated) — the free-space
          skills' target: there the equivalent's Λ⁻¹ f_c term is only the force sensor's noise
          and bias, which, integrated twice, cost several % of the path;
        * ``"equivalent"``: the free-drive equivalent ÿ − Λ⁻¹ f_c (f_c is the force of the
          environment on the end effector, up when pressing down; ÿ by differentiating the
          recorded velocity) — what reproduces the motion *and* the contact force;
        * ``"press"``: the equivalent along z (the push into the part) but the measured ÿ
          laterally (x, y). Laterally the part's reaction is not something to push against: the
          cap's tab shoves the finger +x as the lid tips, the operator's stiff hold answered with
          a −x push, and a primitive that replays that push where the tab does not shove drifts
          off the tab. The lateral hold comes from the primitive's own spring instead
          (:data:`pbhw.learning.skill_fitting.CONTACT_ALPHA_Z`). Measured figures for each choice:
          docs/experiments.md."""
        if kind == "commanded":
            return np.asarray(self.robot["a_cmd_m_s2"], dtype=float)
        ydd = np.gradient(self.robot["v_ee_m_s"], self.period_s, axis=0)
        eq = np.asarray(ydd - self.robot["a_ext_m_s2"], dtype=float)
        if kind == "measured":
            return np.asarray(ydd, dtype=float)
        if kind == "equivalent":
            return eq
        if kind == "press":
            return np.concatenate([ydd[:, :2], eq[:, 2:]], axis=1)
        valid = "commanded, measured, equivalent, press"
        raise ConfigError("demonstration.action", f"unknown action {kind!r}; valid: {valid}")

    def skill_demonstration(
        self,
        skill: str,
        period_s: float = 0.01,
        action: ActionKind = "commanded",
    ) -> Demonstration:
        """One skill's part as a :class:`pbhw.policy.dmp.Demonstration` sampled every ``period_s``
        [s] (box-averaged over each period; positions and features taken at the sample).

        ``features`` hold every blending-state entry's raw value, plus ``<entry>_valid``
        (0/1) so the caller can neutralise invalid samples the way the closed loop does;
        ``final_features`` the values at the tick that ended the segment (goals).
        """
        if skill not in self.segments:
            raise ConfigError("demonstration.skill", f"{self.path}: no {skill!r} segment; has {sorted(self.segments)}")
        i0, i1 = self.segments[skill]
        step = max(1, round(period_s / self.period_s))
        idx = np.arange(i0, i1, step)
        acc = self.action(action)[i0:i1]
        n = len(idx)
        acc_avg = np.array([acc[k * step : (k + 1) * step].mean(axis=0) for k in range(n)])
        feats: dict[str, FloatArray] = {}
        for name in ENTRIES:
            feats[name] = np.asarray(self.state[name][idx], dtype=float).reshape(n, SIZES[name])
            feats[f"{name}_valid"] = np.asarray(self.state[f"{name}_valid"][idx], dtype=float).reshape(n, 1)
        # The tick that ended the segment (the skill switch; for contact the touch tick, whose
        # force is the goal f_g: the last sample above lies up to a period before it).
        i_end = min(i1, len(self.robot["time_s"]) - 1)
        final: dict[str, FloatArray] = {}
        for name in ENTRIES:
            final[name] = np.asarray(self.state[name][i_end], dtype=float).reshape(SIZES[name])
            final[f"{name}_valid"] = np.asarray(self.state[f"{name}_valid"][i_end], dtype=float).reshape(1)
        return Demonstration(
            dt_s=step * self.period_s,
            y=np.asarray(self.robot["p_ee_m"][idx], dtype=float),
            features=feats,
            yd=np.asarray(self.robot["v_ee_m_s"][idx], dtype=float),
            ydd=acc_avg,
            final_features=final,
        )


def load_demonstration(path: str | Path) -> RecordedDemonstration:
    """Read a demonstration file written by :func:`record_demonstration`."""
    raw = read_trial(path)
    attrs = raw["attrs"]
    if attrs.get("method") != "demonstration":
        raise ConfigError("demonstration", f"{path}: not a demonstration log (method={attrs.get('method')!r})")
    segs = {k: (int(v[0]), int(v[1])) for k, v in dict(attrs.get("segments", {})).items()}
    return RecordedDemonstration(Path(path), attrs, raw["robot"], raw["state"], raw["reward"]["progress"], segs)


def load_demonstrations(directory: str | Path, only_successful: bool = True) -> list[RecordedDemonstration]:
    """All ``demo_*.h5`` files in ``directory`` in name order (by default successful ones only)."""
    demos = [load_demonstration(p) for p in sorted(Path(directory).glob("demo_*.h5"))]
    return [d for d in demos if d.success or not only_successful]


def segment_by_features(
    demo: RecordedDemonstration,
    hover_m: float = 0.04,
    contact_force_N: float = 2.5,
) -> dict[str, tuple[int, int]]:
    """Skill segments of a free-drive recording without marks, from its features:

    * reach: from the start until the end effector is within ``hover_m`` [m] of the tracked
      near-plane object in the horizontal plane and its speed is low (< 2 cm/s);
    * adjust: from there until it is below the height it had at the end of reach by 2/3 of
      the way to the part (the near object's height);
    * contact: until |f_c| first reaches ``contact_force_N`` [N];
    * final: until the reward progress first exceeds the task's success threshold.

    Returns the segments found (missing ones are left out)."""
    skills = task_skills(demo.task)
    p, v = demo.robot["p_ee_m"], demo.robot["v_ee_m_s"]
    g = demo.state["g_obj_n_m"]
    n = len(p)
    speed = np.linalg.norm(v, axis=1)
    lateral = np.linalg.norm((g - p)[:, :2], axis=1)
    near = np.flatnonzero(np.isfinite(lateral) & (lateral < hover_m) & (speed < 0.02))
    if not near.size:
        return {}
    i_adj = int(near[0])
    segs: dict[str, tuple[int, int]] = {"reach": (0, i_adj)}
    z_goal = g[i_adj, 2] + 0.015
    z_start = p[i_adj, 2]
    below = np.flatnonzero(p[i_adj:, 2] < z_start - 2.0 / 3.0 * (z_start - z_goal))
    if not below.size:
        return segs
    i_con = i_adj + int(below[0])
    segs["adjust"] = (i_adj, i_con)
    f = np.linalg.norm(demo.state["f_c"], axis=1)
    touch = np.flatnonzero(f[i_con:] >= contact_force_N)
    if not touch.size:
        return segs
    i_fin = i_con + int(touch[0])
    segs["contact"] = (i_con, i_fin)
    done = np.flatnonzero(demo.progress[i_fin:] > SUCCESS_THRESHOLD[demo.task])
    segs[skills[-1]] = (i_fin, i_fin + int(done[0]) + 1 if done.size else n)
    return segs
