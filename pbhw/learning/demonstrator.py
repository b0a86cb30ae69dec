"""Demonstration recorder: an operator moves the arm through a task while every control tick
the end-effector motion and the blending-state features are recorded and segmented into the
skills reach → adjust → contact → final skill (paper section III-E).

Two operators drive :func:`record_demonstration`, which uses only the arm's interface and sends
every torque through the safety layer: :class:`pbhw.learning.demonstration_operator.FreeDriveOperator`
(bench: zero torque, the person guides the arm; skill boundaries marked or found by
:func:`pbhw.learning.recorded_demonstration.segment_by_features`) and
:class:`pbhw.learning.scripted_operator.ScriptedOperator` (sim: minimum-jerk phases with seeded
variation through the OSC; :func:`record_demonstrations` records a seeded set of them).
Each demonstration is a trial-log HDF5 file (``method="demonstration"``) with the robot's
motion, the commanded and the contact-equivalent accelerations, every s_t entry and the reward
progress per tick; :func:`pbhw.learning.recorded_demonstration.load_demonstration` reads it back
and :meth:`~pbhw.learning.recorded_demonstration.RecordedDemonstration.skill_demonstration` cuts
one skill out for regression. The regression target is the commanded acceleration, not the
measured one (in contact the arm does not move while the command presses). The file layout and
why: docs/training.md.
"""

from __future__ import annotations

import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pbhw.control.kinematics import ArmDynamics
from pbhw.control.osc import CartesianAccelerationController
from pbhw.control.realtime import realtime_loop
from pbhw.control.safety import SafetyLayer
from pbhw.control.workspace import R_O_EE_DOWN, start_configuration
from pbhw.errors import PbhwError
from pbhw.evaluation.trial_log import TrialLogWriter
from pbhw.learning.demonstration_operator import NO_SKILL, Operator, OperatorCommand, Tick
from pbhw.learning.scripted_operator import ScriptedOperator, Variation, press_point
from pbhw.rig import Rig, open_rig
from pbhw.samples import FloatArray, RobotState
from pbhw.sensing.blending_state import ENTRIES, BlendingState
from pbhw.sensing.pipeline import SensingPipeline
from pbhw.tasks import SUCCESS_THRESHOLD, reward_progress, task_skills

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


def _operator_torque(
    ctrl: CartesianAccelerationController, state: RobotState, cmd: OperatorCommand, dyn: ArmDynamics
) -> tuple[FloatArray, FloatArray]:
    """The torque (7,) [Nm] the operator's command asks for and the OSC's commanded acceleration
    (3,) [m/s²]; zero torque and zero acceleration in free-drive (no command)."""
    if cmd.a_des_m_s2 is None:
        return np.zeros_like(state.q), np.zeros(3)
    osc = ctrl.compute(state, cmd.a_des_m_s2, dyn)
    return osc.tau_Nm, osc.a_cmd_m_s2


def _state_fields(s_t: BlendingState) -> dict[str, Any]:
    """One tick's sample of the ``state`` stream: every blending-state entry's value and
    ``<entry>_valid``, and the tracked objects' positions g_obj_f_m, g_obj_n_m (3,) [m] (NaN
    without a track)."""
    fields: dict[str, Any] = {}
    for name in ENTRIES:
        fields[name] = s_t[name].value
        fields[f"{name}_valid"] = s_t[name].valid
    nan3 = np.full(3, np.nan)
    fields["g_obj_f_m"] = nan3 if s_t.g_obj_f_m is None else s_t.g_obj_f_m
    fields["g_obj_n_m"] = nan3 if s_t.g_obj_n_m is None else s_t.g_obj_n_m
    return fields


def _close_log(
    log: TrialLogWriter,
    safety: SafetyLayer,
    monitor: SuccessMonitor,
    skill_log: list[int],
    skills: Sequence[str],
    duration: float,
    timed_out: bool,
) -> DemoResult:
    """Write the safety layer's events and the outcome (success held at the end, segments,
    interventions) into the log and close it; the demonstration's result."""
    for ev in safety.events:
        log.event(ev.time_s, f"safety:{ev.kind}", ev.detail)
    segments = _segments(np.asarray(skill_log), skills)
    success = monitor.succeeded  # held at the end of the demonstration
    interventions = {k: n for k, n in safety.counts.items() if n}
    out = log.close(
        success=bool(success), duration_s=duration, skills=list(skills),
        segments={k: list(v) for k, v in segments.items()}, safety_interventions=interventions,
        final_progress=monitor.progress, timed_out=timed_out,
    )  # fmt: skip
    return DemoResult(out, bool(success), duration, segments, interventions, monitor.progress)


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
            tau_req, a_cmd = _operator_torque(ctrl, state, cmd, dyn)
            result = safety.filter(state, tau_req, dynamics=dyn)
            arm.write_torque(result.tau_Nm)
            f_c = s_t["f_c"].value
            # Λ⁻¹ f: the acceleration the sensed contact force corresponds to (translation block).
            a_ext = (dyn.J[:3] @ dyn.Minv @ dyn.J[:3].T) @ f_c
            log.append(
                "robot", time_s=state.time, p_ee_m=p, v_ee_m_s=v, q_rad=state.q, dq_rad_s=state.dq,
                tau_sent_Nm=result.tau_Nm, a_cmd_m_s2=a_cmd, a_ext_m_s2=a_ext, skill=cmd.skill,
            )  # fmt: skip
            log.append("state", **_state_fields(s_t))
            log.append("reward", progress=monitor.progress)
            if cmd.skill != (skill_log[-1] if skill_log else NO_SKILL):
                log.event(state.time, "skill", skills[cmd.skill] if cmd.skill >= 0 else "none")
            skill_log.append(cmd.skill)
            if result.stopped:
                log.event(state.time, "safety_stop", safety.stop_cause)
                break
            if cmd.done:
                break
    timed_out = bool(getattr(operator, "timed_out", False))
    return _close_log(log, safety, monitor, skill_log, skills, state.time - t0, timed_out)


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
