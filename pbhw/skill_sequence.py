"""Skills fitted from demonstrations and the paper's baseline 1: the skills run one after the
other in a fixed order, each for a fixed duration.

Fitting (:func:`fit_skill`). One :class:`pbhw.dmp.DMP` per skill by the ridge regression of
:meth:`pbhw.dmp.DMP.fit` over that skill's segment of every successful demonstration
(:mod:`pbhw.demonstrator`), sampled at the policy period. The regression target is the
operator's commanded acceleration (the DMP's output is the desired acceleration handed to the
OSC, see :mod:`pbhw.demonstrator`; by default its free-drive equivalent ÿ − Λ⁻¹ f_c). Goals
(b_g, f_g, p_g) are the mean over the demonstrations of the value at the tick that ended the
skill (for contact the touch tick: f_g ≈ 5 N, where the last 10 ms sample before it read
~0.6 N); invalid samples are held / neutralised exactly as the closed loop does
(:class:`pbhw.dmp.FeatureHold`, :meth:`pbhw.dmp.DMP.demo_phi`). Reach and adjust are
goal-relative: their distance feature moves the attractor to the sensed target
(:mod:`pbhw.dmp`).

Measured (10 scripted demonstrations, seed 0; 10 trials, seeds 1000–1009; 2-core CPU):
baseline-1 success 3/10 on open_cap (was 0/10 with the attractor at y_0), durations of the
successes 5.57–5.68 s, peak low-passed accelerations 0.8–1.1 / 0.4–0.6 / 1.6–1.8 m/s² (x/y/z),
largest commanded |ÿ| 4–12 m/s². Reach and adjust now end within ~1 cm of the press point from
every start; the failures are the final press: it drifts 2–3 cm in −x off the tab and is
stopped at 35 N contact force (the regressed equivalent action carries the tab's lateral
reaction force as a −x push).

Baseline 1 (:func:`run_baseline1`). Order reach → adjust → contact → final skill, with fixed
durations (by default the mean demonstrated duration of each skill, :func:`mean_durations`).
At each skill start the DMP is reset with y_0 = the current end-effector position and phase
x = 1. Every policy step (``policy_period_s``, 10 ms by default = the sim's force rate) φ comes
from the :class:`~pbhw.sensing.SensingPipeline` state, and ÿ = DMP(φ, y, ẏ) is computed from
the *measured* end-effector position and velocity; the phase advances by exp(−τ Δt). Every
control tick the held ÿ goes through the OSC and the safety layer. Success is read from the
reward sensor (:class:`pbhw.demonstrator.SuccessMonitor`, held), as in the demonstrations.

Closed-loop stability of the fitted weights: tests/test_dmp.py (fed-back reach from new starts).
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from pbhw.demonstrator import (
    RecordedDemonstration,
    SuccessMonitor,
    task_skills,
)
from pbhw.dmp import DMP, SKILLS, Demonstration, Skill
from pbhw.errors import ConfigError, PbhwError
from pbhw.metrics import max_abs_acceleration
from pbhw.osc import CartesianAccelerationController
from pbhw.realtime import realtime_loop
from pbhw.rig import Rig, open_rig
from pbhw.safety import SafetyLayer
from pbhw.samples import FloatArray
from pbhw.sensing import SensingPipeline
from pbhw.trial_log import TrialLogWriter
from pbhw.workspace import R_O_EE_DOWN, start_configuration

POLICY_PERIOD_S = 0.01
"""Default policy step [s] (the sim's force-feature rate, 100 Hz)."""


# --------------------------------------------------------------------------------- fitting


def skill_goals(skill: Skill, demos: Sequence[Demonstration]) -> dict[str, FloatArray]:
    """Goal values per goal source: mean over demonstrations of the value at the event that
    ended the skill (:meth:`Demonstration.final_value`: the switch tick, e.g. the touch tick for
    f_g, else the last valid sample) [unit of the entry]; ConfigError if a demonstration never
    has a valid one."""
    goals: dict[str, FloatArray] = {}
    for src in skill.goal_sources:
        finals = []
        for i, d in enumerate(demos):
            v = d.final_value(src)
            if v is None:
                raise ConfigError(f"fit.{skill.name}.demos[{i}]", f"no valid {src} sample")
            finals.append(v)
        goals[src] = np.mean(finals, axis=0)
    return goals


def skill_demonstrations(
    recorded: Sequence[RecordedDemonstration],
    skill: str,
    period_s: float = POLICY_PERIOD_S,
    action: Literal["commanded", "equivalent"] = "equivalent",
) -> list[Demonstration]:
    """The ``skill`` segment of each recording as a :class:`Demonstration` (raw features).

    ``action="equivalent"`` (default) imitates ÿ − Λ⁻¹ f_c, the acceleration a controller must
    command to reproduce the demonstrated motion *and* its contact force (equal to ÿ in free
    space; available on the bench in free-drive too); ``"commanded"`` the operator's command
    (sim only; it also carries the operator's PD corrections and tremor, which fit worse)."""
    return [r.skill_demonstration(skill, period_s, action) for r in recorded if skill in r.segments]


def fit_skill(
    skill: str | Skill,
    demos: Sequence[Demonstration],
    *,
    ridge: float = 1e-3,
    n_basis: int = 10,
    period_s: float = POLICY_PERIOD_S,
    hold_T: float = 0.0,
) -> DMP:
    """One DMP for ``skill`` by ridge regression over ``demos`` (see the module docstring).

    Args:
        skill: Skill name (``pbhw.dmp.SKILLS``) or spec.
        demos: The skill's demonstrations (from :func:`skill_demonstrations`).
        ridge: Relative Tikhonov coefficient of :meth:`DMP.fit`.
        n_basis: Gaussian bases K.
        period_s: Integration sub-step limit [s] (the policy period).
        hold_T: Passed to :meth:`DMP.fit`: 0 (default) fits the segment as recorded (the
            demonstrations end at a skill switch, not at rest).
    """
    spec = SKILLS[skill] if isinstance(skill, str) else skill
    if not demos:
        raise ConfigError(f"fit.{spec.name}", "no demonstrations")
    goals = skill_goals(spec, demos)
    return DMP.fit(spec, demos, ridge=ridge, goals=goals, hold_T=hold_T, n_basis=n_basis, max_dt_s=period_s)


def fit_skills(recorded: Sequence[RecordedDemonstration], **kwargs: Any) -> dict[str, DMP]:
    """A DMP per skill of the recordings' task (keyword arguments go to :func:`fit_skill`)."""
    if not recorded:
        raise ConfigError("fit", "no recorded demonstrations")
    task = recorded[0].task
    return {s: fit_skill(s, skill_demonstrations(recorded, s), **kwargs) for s in task_skills(task)}


def reproduction_rmse(dmp: DMP, demo: Demonstration) -> tuple[float, float]:
    """Open-loop reproduction of a demonstration: the DMP integrated from its start with its
    recorded features (held / neutralised as online, :meth:`DMP.demo_phi`) and velocity;
    returns (RMSE [m], RMSE / amplitude)."""
    phi = dmp.demo_phi(demo)
    yd0 = None if demo.yd is None else demo.yd[0]
    _, y, _ = dmp.integrate(phi, demo.t[-1], demo.dt_s, y0=demo.y[0], yd0=yd0)
    rmse = float(np.sqrt(np.mean(np.sum((y - demo.y) ** 2, axis=1))))
    return rmse, rmse / max(demo.amplitude_m, 1e-9)


def mean_durations(recorded: Sequence[RecordedDemonstration]) -> dict[str, float]:
    """Mean demonstrated duration [s] of each skill."""
    out: dict[str, list[float]] = {}
    for r in recorded:
        for s, (i0, i1) in r.segments.items():
            out.setdefault(s, []).append((i1 - i0) * r.period_s)
    return {s: float(np.mean(v)) for s, v in out.items()}


# --------------------------------------------------------------------------------- baseline 1


@dataclass
class EpisodeResult:
    """One baseline-1 episode.

    Attributes:
        success: Reward-sensor success, held at the end.
        duration_s: Time from the start until success was first held (or the whole episode) [s].
        safety_stopped: The safety layer latched a stop.
        stop_cause: Why, if it did (or the arm's reflex message).
        reflex: The arm's own reflex (collision thresholds) stopped it.
        interventions: Safety intervention ticks by kind (non-zero ones).
        max_a_cmd_m_s2: Largest |ÿ| the DMPs commanded [m/s²].
        peak_acc_m_s2: Largest low-passed end-effector acceleration, per axis (3,) [m/s²].
        finite: Every command was finite.
        final_progress: Reward reading at the end.
        skill_end_m: End-effector position at the end of each skill [m].
    """

    success: bool
    duration_s: float
    safety_stopped: bool
    stop_cause: str
    reflex: bool
    interventions: dict[str, int]
    max_a_cmd_m_s2: float
    peak_acc_m_s2: FloatArray
    finite: bool
    final_progress: float
    skill_end_m: dict[str, FloatArray] = field(default_factory=dict)


def run_baseline1(
    rig: Rig,
    dmps: Mapping[str, DMP],
    durations_s: Mapping[str, float],
    *,
    calibration_dir: str | Path,
    policy_period_s: float = POLICY_PERIOD_S,
    settle_s: float = 0.5,
    log_path: str | Path | None = None,
) -> EpisodeResult:
    """Baseline 1 on ``rig`` from its current pose (see the module docstring).

    After the last skill the arm is held (ÿ = DMP output of the last skill keeps running) for
    ``settle_s`` [s] and success is read then. ``log_path``: optional trial log (HDF5)."""
    task = rig.config.task
    order = task_skills(task)
    missing = [s for s in order if s not in dmps or s not in durations_s]
    if missing:
        raise ConfigError("baseline1", f"no DMP or duration for {missing}")
    cfg, arm, kin = rig.config, rig.arm, rig.kinematics
    pipeline = SensingPipeline(rig, calibration_dir)
    safety = SafetyLayer(cfg.safety, kin)
    monitor = SuccessMonitor(task)
    state = arm.read_state()
    ctrl = CartesianAccelerationController(kin, cfg.control, q_posture_rad=state.q, R_ref=R_O_EE_DOWN)
    arm.write_torque(state.tau_J_d)
    dt = arm.control_period_s
    per_step = max(1, round(policy_period_s / dt))
    log = TrialLogWriter(Path(log_path), {"task": task, "method": "baseline1"}) if log_path else None
    # Schedule: (skill, first tick, last tick) with the settle appended to the last skill.
    schedule, tick = [], 0
    for i, s in enumerate(order):
        n = round(durations_s[s] / dt) + (round(settle_s / dt) if i == len(order) - 1 else 0)
        schedule.append((s, tick, tick + n))
        tick += n
    t0 = state.time
    a_des = np.zeros(3)
    max_a, finite = 0.0, True
    v_hist: list[FloatArray] = []
    skill_end: dict[str, FloatArray] = {}
    first_success: float | None = None
    reflex = ""
    k_skill = -1
    with realtime_loop():
        for k in range(tick):
            state = arm.read_state()
            dyn = kin.compute(state.q, state.dq)
            p, v = dyn.O_T_EE[:3, 3].copy(), dyn.J[:3] @ state.dq
            s_t = pipeline.update(state)
            if monitor.update(rig, state.time) and first_success is None:
                first_success = state.time - t0
            while k_skill + 1 < len(schedule) and k >= schedule[k_skill + 1][1]:
                if k_skill >= 0:
                    skill_end[schedule[k_skill][0]] = p.copy()
                k_skill += 1
                dmps[schedule[k_skill][0]].reset(p, v)
                if log is not None:
                    log.event(state.time, "skill", schedule[k_skill][0])
            dmp = dmps[schedule[k_skill][0]]
            if (k - schedule[k_skill][1]) % per_step == 0:
                if (k - schedule[k_skill][1]) > 0:
                    dmp.state.x *= math.exp(-dmp.tau * per_step * dt)
                a_des = dmp.acceleration(dmp.phi_from_state(s_t), p, v)
                finite = finite and bool(np.all(np.isfinite(a_des)))
                if not np.all(np.isfinite(a_des)):
                    a_des = np.zeros(3)
                max_a = max(max_a, float(np.linalg.norm(a_des)))
            osc = ctrl.compute(state, a_des, dyn)
            result = safety.filter(state, osc.tau_Nm, dynamics=dyn)
            try:
                arm.write_torque(result.tau_Nm)
            except PbhwError as exc:  # the arm's own reflex (collision thresholds) stopped it
                reflex = str(exc)
                break
            v_hist.append(v)
            if log is not None:
                log.append(
                    "robot", time_s=state.time, p_ee_m=p, v_ee_m_s=v, a_des_m_s2=a_des,
                    a_cmd_m_s2=osc.a_cmd_m_s2, tau_sent_Nm=result.tau_Nm, skill=k_skill,
                )  # fmt: skip
                log.append("reward", progress=monitor.progress)
            if result.stopped:
                break
    skill_end[schedule[k_skill][0]] = p.copy()
    peak = max_abs_acceleration(np.asarray(v_hist), dt) if len(v_hist) > 10 else np.zeros(3)
    success = monitor.succeeded
    duration = first_success if (success and first_success is not None) else state.time - t0
    res = EpisodeResult(
        success=success, duration_s=float(duration), safety_stopped=safety.stopped,
        stop_cause=safety.stop_cause or reflex, reflex=bool(reflex),
        interventions={k: n for k, n in safety.counts.items() if n},
        max_a_cmd_m_s2=max_a, peak_acc_m_s2=np.asarray(peak), finite=finite,
        final_progress=monitor.progress, skill_end_m=skill_end,
    )  # fmt: skip
    if log is not None:
        for ev in safety.events:
            log.event(ev.time_s, f"safety:{ev.kind}", ev.detail)
        log.close(
            success=res.success, duration_s=res.duration_s, cause=res.stop_cause,
            interventions=res.interventions, durations_s=dict(durations_s),
        )  # fmt: skip
    return res


def evaluate_baseline1(
    task: str,
    dmps: Mapping[str, DMP],
    durations_s: Mapping[str, float],
    n_trials: int = 10,
    seed: int = 1000,
    log_dir: str | Path | None = None,
    **kwargs: Any,
) -> list[EpisodeResult]:
    """``n_trials`` seeded baseline-1 episodes in sim, trial i with rig seed ``seed + i`` from
    a seeded start in the start cube (the same start distribution as the demonstrations)."""
    results = []
    with tempfile.TemporaryDirectory() as calib:
        for i in range(n_trials):
            s = seed + i
            with open_rig("sim", task=task, seed=s) as rig:
                assert rig.world is not None
                rng = np.random.default_rng(np.random.SeedSequence([s, 0xB1]))
                _, q0 = start_configuration(rig.config, rig.kinematics, rng)
                rig.world.reset(q0)
                path = None if log_dir is None else Path(log_dir) / f"trial_{i:03d}.h5"
                results.append(run_baseline1(rig, dmps, durations_s, calibration_dir=calib, log_path=path, **kwargs))
    return results
