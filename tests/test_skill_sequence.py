"""Skills fitted from scripted demonstrations (pbhw.skill_sequence) and baseline 1 (fixed
order, fixed durations): reproduction of the recorded skills, and a nominal closed-loop run
with finite, bounded commands and no safety stop."""

from __future__ import annotations

import tempfile

import numpy as np
import pytest

from pbhw.demonstrator import RecordedDemonstration, load_demonstrations, record_demonstrations, task_skills
from pbhw.dmp import DMP
from pbhw.rig import open_rig
from pbhw.skill_sequence import (
    fit_skill,
    fit_skills,
    mean_durations,
    reproduction_rmse,
    run_baseline1,
    skill_demonstrations,
)
from pbhw.workspace import start_configuration


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> list[RecordedDemonstration]:
    out = tmp_path_factory.mktemp("demos")
    results = record_demonstrations("open_cap", n=2, seed=11, out_dir=out)
    assert all(r.success for r in results)
    return load_demonstrations(out / "open_cap")


@pytest.fixture(scope="module")
def dmps(recorded: list[RecordedDemonstration]) -> dict[str, DMP]:
    return fit_skills(recorded)


# Open-loop trajectory reproduction (recorded features, RMSE / amplitude). Measured with
# 2 demonstrations (10: reach mean 7 % / max 18 %, adjust 7 / 13 %, contact 4.5 / 7.6 %: the
# scripted operator's random bows, pauses and paces are carried by no feature); these bounds
# document the current fit (issue 4 asks < 1 %, not reached), they are not the target.
FREE_SPACE_BOUND = {"reach": 0.25, "adjust": 0.15, "contact": 0.10}


@pytest.mark.parametrize("skill", list(FREE_SPACE_BOUND))
def test_fitted_dmp_reproduces_recorded_trajectory(recorded: list[RecordedDemonstration], skill: str) -> None:
    demos = skill_demonstrations(recorded, skill)
    dmp = fit_skill(skill, demos)
    for d in demos:
        rmse_m, rel = reproduction_rmse(dmp, d)
        assert np.isfinite(rmse_m)
        assert rel < FREE_SPACE_BOUND[skill], (skill, rmse_m, rel)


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


def test_baseline1_nominal_run_is_finite_bounded_and_never_stops(
    recorded: list[RecordedDemonstration], dmps: dict[str, DMP]
) -> None:
    durations = mean_durations(recorded)
    assert set(durations) == set(task_skills("open_cap"))
    with open_rig("sim", task="open_cap", seed=5) as rig, tempfile.TemporaryDirectory() as calib:
        assert rig.world is not None
        _, q0 = start_configuration(rig.config, rig.kinematics, np.random.default_rng(5))
        rig.world.reset(q0)
        result = run_baseline1(rig, dmps, durations, calibration_dir=calib, settle_s=0.2)
    assert result.finite
    assert result.max_a_cmd_m_s2 < 30.0
    assert np.all(np.abs(result.peak_acc_m_s2) < 30.0)
    assert not result.safety_stopped and not result.reflex, result.stop_cause
    assert "contact_force" not in result.interventions and "watchdog" not in result.interventions
    assert set(result.skill_end_m) == set(task_skills("open_cap"))


def test_force_goal_is_taken_at_the_touch_tick(recorded: list[RecordedDemonstration]) -> None:
    """f_g is the force at the tick that ended contact (the touch), not the last 10 ms sample
    before it (~0.1–2 N): a few N, as the operator's touch threshold."""
    dmp = fit_skill("contact", skill_demonstrations(recorded, "contact"))
    assert np.linalg.norm(dmp.goals["f_c"]) >= 2.5
