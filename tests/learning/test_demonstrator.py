"""Demonstration recorder (pbhw.learning.demonstrator): scripted demonstrations succeed in sim, files
round-trip, segments cover the skills in order, free-drive commands zero torque."""

from __future__ import annotations

import itertools
import tempfile
from pathlib import Path

import numpy as np
import pytest

from pbhw.errors import ConfigError
from pbhw.evaluation.trial_log import read_trial
from pbhw.learning.demonstration_operator import FreeDriveOperator
from pbhw.learning.demonstrator import DemoResult, record_demonstration, record_demonstrations
from pbhw.learning.recorded_demonstration import RecordedDemonstration, load_demonstration
from pbhw.learning.scripted_operator import PressScript, Segment, Variation
from pbhw.rig import open_rig
from pbhw.sensing.blending_state import ENTRIES, SIZES
from pbhw.tasks import task_skills


@pytest.fixture(scope="module")
def cap_demo(tmp_path_factory: pytest.TempPathFactory) -> tuple[DemoResult, RecordedDemonstration]:
    out = tmp_path_factory.mktemp("demos")
    (result,) = record_demonstrations("open_cap", n=1, seed=3, out_dir=out)
    return result, load_demonstration(result.path)


def test_scripted_demonstration_succeeds(cap_demo: tuple[DemoResult, RecordedDemonstration]) -> None:
    result, demo = cap_demo
    assert result.success, result
    assert demo.success and demo.attrs["task"] == "open_cap"
    assert demo.progress[-1] > np.radians(90.0)  # the lid flipped open and stayed open
    assert "contact_force" not in result.safety_interventions and "stopped" not in result.safety_interventions


def test_segments_are_the_skills_in_order(cap_demo: tuple[DemoResult, RecordedDemonstration]) -> None:
    _, demo = cap_demo
    skills = task_skills("open_cap")
    assert list(demo.segments) == list(skills) == demo.attrs["skills"]
    bounds = [demo.segments[s] for s in skills]
    assert bounds[0][0] == 0
    for (_, end), (start, _) in itertools.pairwise(bounds):
        assert end == start
    p = demo.robot["p_ee_m"]
    # reach ends 5.5-14 cm above the press point (Variation.hover_height_m), adjust ~1.5 cm,
    # contact at a few N of force.
    press = p[demo.segments["open_cap"][0]]
    lo, hi = Variation().hover_height_m
    assert lo - 0.015 < p[demo.segments["reach"][1] - 1, 2] - press[2] < hi + 0.015
    assert 0.005 < p[demo.segments["adjust"][1] - 1, 2] - press[2] < 0.025
    f = np.linalg.norm(demo.state["f_c"][demo.segments["contact"][1]], axis=-1)
    assert f >= 2.0


def test_file_round_trips(cap_demo: tuple[DemoResult, RecordedDemonstration]) -> None:
    result, demo = cap_demo
    raw = read_trial(result.path)
    n = len(demo.robot["time_s"])
    assert n == round(result.duration_s / demo.period_s) or abs(n * demo.period_s - result.duration_s) < 0.01
    np.testing.assert_allclose(np.diff(demo.robot["time_s"]), 1e-3, atol=1e-9)
    for name in ENTRIES:
        assert demo.state[name].shape == (n, SIZES[name])
        assert demo.state[f"{name}_valid"].dtype == bool
    np.testing.assert_array_equal(raw["robot"]["p_ee_m"], demo.robot["p_ee_m"])
    assert [e[2] for e in raw["events"] if e[1] == "skill"][:4] == list(task_skills("open_cap"))
    d = demo.skill_demonstration("adjust", 0.01)
    i0, i1 = demo.segments["adjust"]
    assert d.y.shape == (len(range(i0, i1, 10)), 3) and d.dt_s == pytest.approx(0.01)
    np.testing.assert_allclose(d.y[0], demo.robot["p_ee_m"][i0])


def test_free_drive_commands_zero_torque() -> None:
    """Free-drive: zero commanded torque, the safety layer in the loop; the arm (gravity
    compensated by the robot) stays where it is."""
    op = FreeDriveOperator(max_duration_s=0.3)
    with open_rig("sim", task="turn_breaker", seed=0) as rig, tempfile.TemporaryDirectory() as d:
        result = record_demonstration(rig, op, Path(d) / "demo_000.h5", calibration_dir=d)
        demo = load_demonstration(result.path)
    np.testing.assert_array_equal(demo.robot["tau_sent_Nm"], 0.0)
    np.testing.assert_array_equal(demo.robot["a_cmd_m_s2"], 0.0)
    assert np.all(demo.robot["skill"] == -1) and demo.segments == {}
    assert np.ptp(demo.robot["p_ee_m"], axis=0).max() < 5e-3


def test_segment_reference_is_smooth_rest_to_rest() -> None:
    rng = np.random.default_rng(0)
    seg = Segment(np.zeros(3), np.array([0.1, 0.0, -0.2]), 1.5, rng.normal(0, 0.03, 3), 0.2)
    p0, v0, a0 = seg.at(0.0)
    p1, v1, a1 = seg.at(seg.total_s)
    np.testing.assert_allclose(p0, 0.0, atol=1e-12)
    np.testing.assert_allclose(p1, seg.p1, atol=1e-12)
    for x in (v0, a0, v1, a1):
        np.testing.assert_allclose(x, 0.0, atol=1e-9)
    ts = np.linspace(0.0, 1.5, 1501)
    ps = np.array([seg.at(t)[0] for t in ts])
    vs = np.array([seg.at(t)[1] for t in ts])
    np.testing.assert_allclose(np.gradient(ps, ts, axis=0), vs, atol=2e-3)


def test_action_kinds_for_imitation(cap_demo: tuple[DemoResult, RecordedDemonstration]) -> None:
    """measured = ÿ from the recorded velocity; equivalent = ÿ − Λ⁻¹ f_c; press = equivalent
    along z, measured laterally (the tab's lateral reaction is not imitated)."""
    _, demo = cap_demo
    ydd = np.gradient(demo.robot["v_ee_m_s"], demo.period_s, axis=0)
    np.testing.assert_allclose(demo.action("measured"), ydd)
    eq = demo.action("equivalent")
    np.testing.assert_allclose(eq, ydd - demo.robot["a_ext_m_s2"])
    press = demo.action("press")
    np.testing.assert_allclose(press[:, :2], ydd[:, :2])
    np.testing.assert_allclose(press[:, 2], eq[:, 2])
    i0, i1 = demo.segments["open_cap"]
    assert np.abs(demo.robot["a_ext_m_s2"][i0:i1, 0]).max() > 0.5  # the tab does shove laterally
    with pytest.raises(ConfigError, match="unknown action 'bogus'"):
        demo.action("bogus")  # type: ignore[arg-type]


def test_dial_is_turned_by_pressing_not_flicking(tmp_path: Path) -> None:
    """The dial's scripted press turns it past its 60° with the finger on the fin the whole way.
    The turn rate (over 50 ms) stays below a flick's: 100-132 °/s over the 10 recorded
    demonstrations, where the old 32 mm-wide finger body wedged on the tilting fin at ~55° and
    demonstrations got past it only by flicking the light dial (205-255 °/s). And the touch is
    felt before the dial moves, so the contact skill does not turn it."""
    (result,) = record_demonstrations("turn_dial", n=1, seed=2, out_dir=tmp_path)
    demo = load_demonstration(result.path)
    assert result.success, result
    assert "stopped" not in result.safety_interventions and "contact_force" not in result.safety_interventions
    angle = np.asarray(demo.progress)
    assert angle[-1] > np.radians(65.0), np.degrees(angle[-1])
    touch = result.segments["contact"][1] - 1
    assert angle[touch] < np.radians(2.0), np.degrees(angle[touch])  # still at rest when touched
    k = round(0.05 / demo.period_s)
    rate = (angle[k:] - angle[:-k]) / (k * demo.period_s)
    assert rate.max() < np.radians(170.0), np.degrees(rate.max())


def test_press_direction_must_be_a_unit_vector() -> None:
    with pytest.raises(ConfigError, match="press_dir"):
        PressScript((0.0, 0.0, 0.0), (0.01, 0.02), (1.0, 1.2), 0.5, press_dir=(0.0, 0.0, -2.0))
