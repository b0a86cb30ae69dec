"""Skills fitted from scripted demonstrations (pbhw.learning.skill_fitting): reproduction of the
recorded skills, the goals, and baseline 1 (fixed order, fixed durations) in one trial of the
evaluation's protocol, checked against the simulator's press point and the reward sensor."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from pbhw.errors import ConfigError
from pbhw.evaluation.protocol import TrialSpec
from pbhw.evaluation.trial_runner import TrialRunner
from pbhw.learning.demonstrator import record_demonstrations
from pbhw.learning.recorded_demonstration import RecordedDemonstration, load_demonstrations
from pbhw.learning.scripted_operator import press_point
from pbhw.learning.skill_fitting import (
    fit_skill,
    fit_skills,
    mean_durations,
    mean_path_time_s,
    per_demonstration_rmse,
    reproduction_rmse,
    skill_demonstrations,
)
from pbhw.policy.dmp import DMP
from pbhw.policy.interface import PolicyAction
from pbhw.policy.skill_sequence_policy import baseline1
from pbhw.policy.skill_set import SkillSet
from pbhw.rig import open_rig, resolve_config
from pbhw.samples import RobotState
from pbhw.sensing.blending_state import BlendingState


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> list[RecordedDemonstration]:
    out = tmp_path_factory.mktemp("demos")
    results = record_demonstrations("open_cap", n=2, seed=11, out_dir=out)
    assert all(r.success for r in results)
    return load_demonstrations(out / "open_cap")


@pytest.fixture(scope="module")
def dmps(recorded: list[RecordedDemonstration]) -> dict[str, DMP]:
    return fit_skills(recorded)


# Open-loop reproduction after regression on each demonstration alone (issue 4: < 1 % RMSE /
# amplitude; measured on the 10 shipped demonstrations: reach 0.28 % mean / 0.69 % max, adjust
# 0.36 / 0.44 %). The fit over all demonstrations is their mean behaviour and cannot follow each
# one's random bows and pauses (no feature carries them): reach 5 % / 11 %, adjust 7 / 13 %,
# contact 4.4 / 7.9 % over 10; the bounds below document that, they are not the target.
ALL_DEMOS_BOUND = {"reach": 0.25, "adjust": 0.15, "contact": 0.10}


@pytest.mark.parametrize("skill", ["reach", "adjust"])
def test_dmp_reproduces_each_demonstration_within_1_percent(recorded: list[RecordedDemonstration], skill: str) -> None:
    demos = skill_demonstrations(recorded, skill)
    rel = per_demonstration_rmse(skill, demos)
    assert max(rel) < 0.01, rel


@pytest.mark.parametrize("skill", list(ALL_DEMOS_BOUND))
def test_dmp_fitted_on_all_demonstrations_follows_each(recorded: list[RecordedDemonstration], skill: str) -> None:
    demos = skill_demonstrations(recorded, skill)
    dmp = fit_skill(skill, demos)
    for d in demos:
        rmse_m, rel = reproduction_rmse(dmp, d)
        assert np.isfinite(rmse_m)
        assert rel < ALL_DEMOS_BOUND[skill], (skill, rmse_m, rel)


def test_final_skill_reproduces_the_pressing_action(recorded: list[RecordedDemonstration]) -> None:
    """The press moves the arm little while it pushes: its open-loop trajectory is not the
    target, the acceleration (incl. the contact force's equivalent) is. Teacher-forced on the
    recorded states, the DMP's ÿ matches the demonstrated one to < 60 % relative RMSE."""
    demos = skill_demonstrations(recorded, "open_cap")
    dmp = fit_skill("open_cap", demos)
    for d in demos:
        phi, x = dmp.demo_phi(d), dmp.phase(d.t)
        dmp.reset(d.y[0])
        assert d.yd is not None and d.ydd is not None
        pred = np.array([dmp.acceleration(phi[i], d.y[i], d.yd[i], x[i]) for i in range(len(x))])
        rel = np.sqrt(np.mean((pred - d.ydd) ** 2)) / np.sqrt(np.mean(d.ydd**2))
        assert rel < 0.6, rel
        assert np.mean(pred[:, 2]) < 0.0  # it presses down


def test_baseline1_through_the_trial_protocol_presses_where_the_operator_did(
    recorded: list[RecordedDemonstration], dmps: dict[str, DMP], tmp_path: Path
) -> None:
    """Baseline 1 (skills from 2 demonstrations) in one evaluation trial: the contact skill
    ends within 1 cm laterally of the press point (simulator ground truth), nothing stops the
    arm, and the cap opens (reward sensor)."""
    skills = SkillSet("open_cap", dmps, mean_durations(recorded))
    policy = baseline1(skills)
    ends: dict[str, np.ndarray] = {}
    act = policy.act

    def spy(state: RobotState, s_t: BlendingState) -> PolicyAction:
        out = act(state, s_t)
        ends[str(policy.active_skill)] = state.O_T_EE[:3, 3].copy()
        return out

    policy.act = spy  # type: ignore[method-assign]
    spec = TrialSpec("open_cap", "baseline1", "all", 0, 5, "sim", str(tmp_path / "trial.h5"))
    with open_rig(config=resolve_config("sim", task="open_cap", seed=spec.trial_seed)) as rig:
        target = press_point(rig)
        record = TrialRunner(rig, spec, policy).run()
    assert record.outcome.cause not in ("safety_stop", "reflex", "arm_error"), record.detail
    assert np.linalg.norm((ends["contact"] - target)[:2]) < 0.01, ends["contact"] - target
    assert record.outcome.success, record.detail


def test_force_goal_is_taken_at_the_touch_tick(recorded: list[RecordedDemonstration]) -> None:
    """f_g is the force at the tick that ended contact (the touch), not the last 10 ms sample
    before it (~0.1–2 N): a few N, as the operator's touch threshold."""
    dmp = fit_skill("contact", skill_demonstrations(recorded, "contact"))
    assert np.linalg.norm(dmp.goals["f_c"]) >= 2.5


def test_path_time_is_where_the_path_length_reaches_the_fraction(recorded: list[RecordedDemonstration]) -> None:
    whole = mean_path_time_s(recorded, "reach", 1.0)
    assert whole == pytest.approx(mean_durations(recorded)["reach"], abs=0.01)  # one policy period
    times = [mean_path_time_s(recorded, "reach", q) for q in (0.25, 0.5, 0.7, 0.9)]
    assert all(a < b for a, b in itertools.pairwise(times)) and times[-1] < whole
    # at that time each segment's travelled length first reaches the fraction of its whole
    for one in recorded:
        (demo,) = skill_demonstrations([one], "reach")
        k = round(mean_path_time_s([one], "reach", 0.7) / demo.dt_s)
        travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(demo.y, axis=0), axis=1))])
        assert travelled[k] >= 0.7 * travelled[-1] > travelled[k - 1]
    with pytest.raises(ConfigError, match="path_fraction"):
        mean_path_time_s(recorded, "reach", 0.0)
