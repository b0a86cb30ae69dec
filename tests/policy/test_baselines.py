"""Baselines 1 and 2 as evaluation policies (pbhw.policy.skill_sequence_policy,
pbhw.learning.baseline2) and the skill set they are built from (pbhw.policy.skill_set):
switching at the trigger times, artifacts that round-trip through
pbhw.policy.interface.load_policy, task-mismatch errors, and baseline 2's REPS learning trigger
times on a toy return whose optimum is known, and REPS refinement of a skill on its own reward."""

from __future__ import annotations

import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from pbhw.errors import ConfigError
from pbhw.learning.baseline2 import Baseline2Config, train_baseline2
from pbhw.learning.presets import TRANSFER_REFINE
from pbhw.learning.skill_refinement import (
    RefineConfig,
    SkillProbe,
    demonstrated_offset,
    demonstrated_press,
    refine_skill,
)
from pbhw.learning.training_episode import EpisodeResult, EpisodeRunner
from pbhw.policy.demonstration import Demonstration
from pbhw.policy.dmp import DMP
from pbhw.policy.interface import PolicyAction, PolicyArtifactError, PolicyContext, load_policy
from pbhw.policy.skill_sequence_policy import SkillSequencePolicy, baseline1, save_baseline
from pbhw.policy.skill_set import SkillSet, SkillSetError, load_skills
from pbhw.policy.skill_spec import SKILLS
from pbhw.samples import RobotState
from pbhw.sensing.blending_state import SIZES, BlendingState, Entry


def _skillset(task: str = "open_cap", seed: int = 0) -> SkillSet:
    """A skill set with random (finite) weights and goals, so round trips are checked on values."""
    rng = np.random.default_rng(seed)
    final = {"open_cap": "open_cap", "turn_dial": "turn_dial", "turn_breaker": "turn_breaker"}[task]
    dmps = {}
    for name in ("reach", "adjust", "contact", final):
        spec = SKILLS[name]
        goals = {s: rng.normal(size=SIZES[s]) for s in spec.goal_sources}
        dmp = DMP(spec, goals=goals, targets={s: rng.normal(size=3) for s in spec.target_sources})
        dmp.weights = 0.01 * rng.normal(size=dmp.weights.shape)
        dmps[name] = dmp
    durations = {"reach": 2.0, "adjust": 1.4, "contact": 0.7, final: 1.0}
    return SkillSet(task, dmps, durations, {"seed": seed})


def _state(t_s: float, p_m: np.ndarray) -> RobotState:
    T = np.eye(4)
    T[:3, 3] = p_m
    z7 = np.zeros(7)
    return RobotState(t_s, t_s, z7, z7, z7, z7, z7, T)


def test_skill_sequence_switches_at_the_trigger_times_and_restarts_each_skill_where_the_arm_is() -> None:
    skills = _skillset()
    policy = SkillSequencePolicy("baseline2", skills, {"reach": 0.5, "adjust": 0.3, "contact": 0.2})
    policy.reset(PolicyContext("open_cap", 0, 0))
    seen: dict[str, tuple[float, np.ndarray, np.ndarray]] = {}
    for k in range(150):
        t = 10.0 + 0.01 * k
        p = np.array([0.5 + 0.1 * t, 0.0, 0.3])
        act = policy.act(_state(t, p), BlendingState(t))
        name = policy.active_skill
        assert name is not None and act.ratios[name] == 1.0 and sum(act.ratios.values()) == 1.0
        assert np.all(np.isfinite(act.a_des_m_s2))
        if name not in seen:
            dmp = policy.active_dmp
            assert dmp is not None
            seen[name] = (round(t - 10.0, 6), dmp.state.y0.copy(), p)
    assert [s for s in seen] == ["reach", "adjust", "contact", "open_cap"]
    starts = {name: v[0] for name, v in seen.items()}
    assert starts == pytest.approx({"reach": 0.0, "adjust": 0.5, "contact": 0.8, "open_cap": 1.0})
    for _, y0, p in seen.values():  # y_0 = the end-effector position at the switch
        np.testing.assert_allclose(y0, p)
    # The DMPs are the trial's own copies: the skill set is untouched.
    assert skills.dmps["reach"].state.x == 1.0


def test_baseline1_uses_the_demonstrated_durations() -> None:
    policy = baseline1(_skillset())
    assert policy.switch_s == {"reach": 2.0, "adjust": 1.4, "contact": 0.7}
    with pytest.raises(Exception, match=r"contact"):
        SkillSequencePolicy("baseline1", _skillset(), {"reach": 1.0, "adjust": 1.0})


def test_baseline_artifacts_round_trip_through_load_policy(tmp_path: Path) -> None:
    skills = _skillset(seed=3)
    for method, switch in (("baseline1", None), ("baseline2", {"reach": 1.7, "adjust": 1.1, "contact": 0.4})):
        policy = baseline1(skills) if switch is None else SkillSequencePolicy(method, skills, switch)
        save_baseline(policy, tmp_path, {"seed": 3, "command": "test"})
        loaded = load_policy(method, "open_cap", tmp_path)
        assert isinstance(loaded, SkillSequencePolicy) and loaded.name == method
        assert loaded.switch_s == pytest.approx(policy.switch_s)
        for name in skills.skills:
            a, b = loaded.skills.dmps[name], skills.dmps[name]
            np.testing.assert_array_equal(a.weights, b.weights)
            assert a.alpha_z == b.alpha_z and a.skill == b.skill
            for src in b.targets:
                np.testing.assert_array_equal(a.targets[src], b.targets[src])


def test_a_baseline_artifact_of_another_task_is_refused(tmp_path: Path) -> None:
    save_baseline(baseline1(_skillset()), tmp_path)
    src = tmp_path / "baseline1"
    shutil.copy(src / "open_cap.pt", src / "turn_dial.pt")
    shutil.copy(src / "open_cap.json", src / "turn_dial.json")
    with pytest.raises(PolicyArtifactError, match="trained for task 'open_cap', not 'turn_dial'"):
        load_policy("baseline1", "turn_dial", tmp_path)
    # The .json edited to claim the other task: the .pt itself still says open_cap.
    meta = (src / "turn_dial.json").read_text().replace('"task": "open_cap"', '"task": "turn_dial"', 1)
    (src / "turn_dial.json").write_text(meta)
    with pytest.raises(PolicyArtifactError, match="open_cap"):
        load_policy("baseline1", "turn_dial", tmp_path)
    policy = load_policy("baseline1", "open_cap", tmp_path)
    with pytest.raises(PolicyArtifactError, match="not 'turn_breaker'"):
        policy.reset(PolicyContext("turn_breaker", 0, 0))


def test_skill_set_round_trip_transfer_and_errors(tmp_path: Path) -> None:
    skills = _skillset(seed=5)
    path = skills.save(tmp_path / "open_cap.pt")
    back = load_skills(path, "open_cap")
    assert back.provenance["seed"] == 5 and back.durations_s == skills.durations_s
    for name in skills.skills:
        np.testing.assert_array_equal(back.dmps[name].weights, skills.dmps[name].weights)
    prims = back.primitives()
    assert len(prims) == 4 and prims[0].dmp is not back.dmps["reach"]
    with pytest.raises(SkillSetError, match="not 'turn_dial'"):
        load_skills(path, "turn_dial")
    with pytest.raises(SkillSetError, match="not found"):
        load_skills(tmp_path / "missing.pt")
    (tmp_path / "bad.pt").write_bytes(b"not a torch file")
    with pytest.raises(SkillSetError, match="not a readable"):
        load_skills(tmp_path / "bad.pt")
    dial = _skillset("turn_dial", seed=9)
    moved = skills.with_final_from(dial)
    assert moved.task == "turn_dial" and moved.skills[-1] == "turn_dial"
    np.testing.assert_array_equal(moved.dmps["reach"].weights, skills.dmps["reach"].weights)
    np.testing.assert_array_equal(moved.dmps["turn_dial"].weights, dial.dmps["turn_dial"].weights)
    with pytest.raises(SkillSetError, match="no DMP for skill 'open_cap'"):
        SkillSet("open_cap", {k: v for k, v in skills.dmps.items() if k != "open_cap"}, skills.durations_s)


class _ToyRunner(EpisodeRunner):
    """Stands in for the trial protocol: the return peaks at known trigger durations and is
    noisy (seeded per episode), like a success-and-time return would be."""

    OPTIMUM = np.array([1.3, 0.9, 0.45])

    def __init__(self) -> None:
        super().__init__("open_cap")
        self.indices: list[int] = []

    def run(self, policy: SkillSequencePolicy, index: int) -> EpisodeResult:  # type: ignore[override]
        self.indices.append(index)
        d = np.array([policy.switch_s[n] for n in ("reach", "adjust", "contact")])
        noise = np.random.default_rng(index).normal(0.0, 0.01)
        ret = float(-np.sum(((d - self.OPTIMUM) / 0.3) ** 2) + noise)
        return EpisodeResult(index, ret > -0.1, 1.0, float(d.sum()), (0.0, 0.0, 0.0), "", ret, 0.0)


def test_baseline2_reps_learns_the_trigger_times_on_a_toy_return(tmp_path: Path) -> None:
    skills = _skillset()  # starts at the demonstrated (2.0, 1.4, 0.7): 0.7 s, 0.5 s, 0.25 s off
    cfg = Baseline2Config(iterations=15, samples=12, epsilon=0.5, init_std_s=0.3)
    runner = _ToyRunner()
    out = train_baseline2(skills, runner, cfg, seed=1, checkpoint=tmp_path / "ck.json")  # type: ignore[arg-type]
    learnt = np.array([out.policy.switch_s[n] for n in ("reach", "adjust", "contact")])
    # From 0.7 / 0.5 / 0.25 s off to within 0.1 s of the optimum on every trigger time.
    np.testing.assert_allclose(learnt, _ToyRunner.OPTIMUM, atol=0.1)
    assert out.episodes == 15 * 12 and runner.indices == list(range(15 * 12))
    assert all(kl == pytest.approx(0.5, abs=1e-3) for kl in out.stats["kl_per_update"])
    # Resume from the finished checkpoint: nothing more is run, the same policy comes back.
    again = _ToyRunner()
    resumed = train_baseline2(skills, again, cfg, seed=1, checkpoint=tmp_path / "ck.json", resume=True)  # type: ignore[arg-type]
    assert again.indices == [] and resumed.policy.switch_s == pytest.approx(out.policy.switch_s)


@dataclass
class _PointMassRunner(EpisodeRunner):
    """A double integrator in place of the arm: the policy's acceleration moves the end
    effector, s_t carries d^f = target − p (always valid) and a zero contact force."""

    target_m: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def run(self, policy: SkillSequencePolicy, index: int) -> EpisodeResult:  # type: ignore[override]
        rng = np.random.default_rng(index)
        p, v = np.array([0.4, 0.0, 0.45]) + rng.uniform(-0.05, 0.05, 3), np.zeros(3)
        policy.reset(PolicyContext("open_cap", index, index))
        dt = 0.01
        for k in range(round(self.protocol.time_limit_s / dt)):
            t = 100.0 + k * dt
            entries = dict(BlendingState(t).entries)
            entries["d_f"] = Entry(self.target_m - p, 0.0, True)
            entries["f_c"] = Entry(np.zeros(3), 0.0, True)
            a = policy.act(_state(t, p), BlendingState(t, entries, p_ee_m=p.copy())).a_des_m_s2
            v = v + dt * a
            p = p + dt * v
        return EpisodeResult(index, False, 0.0, self.protocol.time_limit_s, (0.0, 0.0, 0.0), "timeout", 0.0, 0.0)


def test_reach_refinement_with_reps_moves_the_end_to_the_demonstrated_offset(tmp_path: Path) -> None:
    """The reach starts with zero weights and is cut after 1 s, short of its goal; its reward
    is the end's distance from the demonstrated offset (10 cm above the sensed target). REPS on
    the reach's 264 weights (its own reward only, 48 episodes) improves the mean return by more
    than 20 % (measured: 28 → 20 cm), and the refined weights are the skill set's."""
    target = np.array([0.6, 0.05, 0.1])
    offset = np.array([0.0, 0.0, 0.1])
    t = np.arange(0.0, 1.0, 0.01)
    demo = Demonstration(0.01, np.tile(target + offset, (len(t), 1)), {"d_f": np.tile(-offset, (len(t), 1))})
    np.testing.assert_allclose(demonstrated_offset([demo], "d_f"), offset)
    skills = _skillset()
    skills.durations_s["reach"] = 1.0  # a 1 s reach episode (the trial is cut after the skill)
    skills.dmps["reach"].weights[:] = 0.0
    runner = _PointMassRunner("open_cap", target_m=target)
    cfg = RefineConfig(iterations=6, samples=8, rel_std=0.0, abs_std=0.02)
    before = skills.dmps["reach"].get_params()
    res = refine_skill(skills, "reach", runner, cfg, demos=[demo], seed=2, checkpoint=tmp_path / "r.json")  # type: ignore[arg-type]
    assert len(res.mean_returns) == 6 and all(kl == pytest.approx(0.5, abs=1e-3) for kl in res.kl)
    assert res.mean_returns[-1] > 0.8 * res.mean_returns[0], res.mean_returns  # −error / 1 cm
    assert not np.array_equal(skills.dmps["reach"].get_params(), before)
    # Scored on its own: the refined reach ends nearer the demonstrated offset than the start.
    probe_err = []
    for w in (before, skills.dmps["reach"].get_params()):
        skills.dmps["reach"].set_params(w)
        probe = SkillProbe("reach", 0.0, offset)
        policy = _probed(skills, probe)
        runner.run(policy, 999)
        probe_err.append(-probe.reward())
    assert probe_err[1] < 0.85 * probe_err[0], probe_err


def test_refinement_episodes_in_two_worker_processes_train_the_same_skill(tmp_path: Path) -> None:
    """A REPS batch's episodes run side by side (``EpisodeRunner.workers``): each policy is a
    copy taken when its sample is set and the probe's record comes back from the worker, so the
    returns, the search and the refined weights are those of one process, bit for bit."""
    target = np.array([0.6, 0.05, 0.1])
    t = np.arange(0.0, 1.0, 0.01)
    demo = Demonstration(0.01, np.tile(target, (len(t), 1)), {"d_f": np.zeros((len(t), 3))})
    cfg = RefineConfig(iterations=2, samples=4, rel_std=0.0, abs_std=0.02)
    runs = []
    for workers in (1, 2):
        skills = _skillset()
        skills.durations_s["reach"] = 0.5
        res = refine_skill(
            skills, "reach", _PointMassRunner("open_cap", target_m=target, workers=workers), cfg, demos=[demo], seed=3,
            checkpoint=tmp_path / f"w{workers}.json",
        )  # fmt: skip
        runs.append((res.mean_returns, skills.dmps["reach"].get_params(), res.curve.rows))
    (ret1, w1, rows1), (ret2, w2, rows2) = runs
    assert len(rows1) == 8 and len({r["return"] for r in rows1}) == 8  # the probe scored each sample differently
    assert rows2 == rows1 and ret2 == ret1
    np.testing.assert_array_equal(w2, w1)


def test_final_skill_press_term_counts_only_the_press_after_the_touch_along_the_demonstrated_press() -> None:
    """The breaker's reward sensor reads only off / on, so the final skill's refinement also
    scores how far it pressed after touching, as a fraction of the demonstrated press (capped).
    The approach before the touch, and motion across the press, count nothing."""
    t = np.arange(0.0, 0.5, 0.01)
    press = np.array([0.0, 0.0, -0.012])
    demos = [
        Demonstration(
            0.01, np.outer(np.sin(np.pi * t / 0.5) * k, press) + np.array([0.5, 0.0, 0.2]), {}
        )  # down and back up
        for k in (0.8, 1.2)
    ]
    np.testing.assert_allclose(demonstrated_press(demos), press, atol=1e-4)  # the deepest point, averaged
    with pytest.raises(ConfigError, match="demonstrations"):
        demonstrated_press([])

    def run(path_m: np.ndarray, force_N: np.ndarray, cap: float = 1.5) -> float:
        probe = SkillProbe("turn_breaker", press_m=press, touch_force_N=1.5, press_cap=cap)
        for k, (p, f) in enumerate(zip(path_m, force_N, strict=True)):
            entries = dict(BlendingState(k * 0.01).entries)
            entries["f_c"] = Entry(np.array([0.0, 0.0, f]), 0.0, True)
            probe.observe("turn_breaker", p, BlendingState(k * 0.01, entries))
        return probe.pressed

    z = np.linspace(0.2, 0.18, 21)  # 2 cm down
    path = np.column_stack([np.full(21, 0.5), np.zeros(21), z])
    touch_at = 10  # touches 1 cm down: the last 1 cm is the press
    force = np.where(np.arange(21) >= touch_at, 3.0, 0.0)
    assert run(path, force) == pytest.approx(0.010 / 0.012, abs=1e-6)
    assert run(path, np.zeros(21)) == 0.0  # never touched: no press
    assert run(path, force, cap=0.5) == pytest.approx(0.5)
    sideways = path.copy()
    sideways[touch_at:, 2] = sideways[touch_at, 2]
    sideways[touch_at:, 0] += np.linspace(0.0, 0.02, 21 - touch_at)
    assert run(sideways, force) == pytest.approx(0.0, abs=1e-9)


def test_a_final_skill_refined_in_another_chain_is_scored_on_what_that_chain_runs(tmp_path: Path) -> None:
    """``refine_skill(chain=...)`` runs its episodes with the given policy (a transferred blend
    in ``pbhw train``) and the probe follows that policy's dominant skill; a non-final skill
    cannot be refined so."""
    from pbhw.learning.skill_refinement import _Probed

    class _Fixed:
        name, primitives = "blend-time", ("contact", "turn_breaker")

        def __init__(self, ratios: dict[str, float]) -> None:
            self.ratios = ratios

        def check_artifact(self, task: str) -> None: ...

        def reset(self, context: PolicyContext) -> None: ...

        def act(self, state: RobotState, s_t: BlendingState) -> PolicyAction:
            return PolicyAction(np.zeros(3), self.ratios)

    seen = []
    for ratios in ({"contact": 0.6, "turn_breaker": 0.4}, {"contact": 0.3, "turn_breaker": 0.7}):
        probe = SkillProbe("turn_breaker")
        _Probed(_Fixed(ratios), probe).act(_state(0.0, np.array([0.5, 0.0, 0.2])), BlendingState(0.0))
        seen.append(probe.y_end is not None)
    assert seen == [False, True]  # observed only while the final skill dominates
    skills = _skillset("turn_breaker")
    with pytest.raises(ConfigError, match="only the final skill"):
        refine_skill(skills, "adjust", _PointMassRunner("open_cap"), RefineConfig(), chain=lambda s: _Fixed({}))  # type: ignore[arg-type]


@dataclass
class _ScheduledReturnRunner(EpisodeRunner):
    """Episode returns set by the REPS iteration of the episode (``base[index // samples]``,
    plus a spread within the batch so the update has weights); the policy is not run."""

    base: tuple[float, ...] = ()
    samples: int = 4

    def run(self, policy: SkillSequencePolicy, index: int) -> EpisodeResult:  # type: ignore[override]
        ret = self.base[index // self.samples] + 0.1 * (index % self.samples)
        return EpisodeResult(index, True, 1.0, 3.0, (0.0, 0.0, 0.0), "", ret, 0.0)


def test_refinement_keeps_the_last_or_the_best_search_mean(tmp_path: Path) -> None:
    """``RefineConfig.keep``: "last" ends on the search mean after the last update; "best" on
    the mean whose batch scored the highest mean return (here iteration 1's, the mean after the
    first update), recomputed by an independent REPS fed the same returns. "best" survives a
    resume mid-run, and a bad value names the field."""
    from pbhw.learning.reps import REPS

    base = (0.0, 2.0, 1.0, -1.0)
    t = np.arange(0.0, 0.5, 0.01)
    demo = Demonstration(0.01, np.outer(np.sin(np.pi * t / 0.5), [0.0, 0.0, -0.01]) + np.array([0.5, 0.0, 0.2]), {})
    got = {}
    for keep in ("last", "best"):
        skills = _skillset()
        w0 = skills.dmps["open_cap"].get_params()
        cfg = RefineConfig(iterations=4, samples=4, keep=keep)
        res = refine_skill(skills, "open_cap", _ScheduledReturnRunner("open_cap", base=base), cfg, demos=[demo],  # type: ignore[arg-type]
                           seed=5, checkpoint=tmp_path / f"{keep}.json")  # fmt: skip
        np.testing.assert_allclose(res.mean_returns, np.array(base) + 0.15)
        got[keep] = (res.kept_iteration, skills.dmps["open_cap"].get_params())
    std = cfg.rel_std * np.abs(w0) + cfg.abs_std
    reps, means = REPS(w0, std, cfg.epsilon, min_std=1e-3 * std, seed=5), []
    for i in range(4):
        means.append(reps.mean.copy())
        reps.tell(reps.ask(4), np.array(base[i]) + 0.1 * np.arange(4))
    assert got["last"][0] == 4 and got["best"][0] == 1
    np.testing.assert_allclose(got["last"][1], reps.mean)
    np.testing.assert_allclose(got["best"][1], means[1])
    assert not np.allclose(means[1], reps.mean)
    # Stopped after two updates and resumed: the best mean is the checkpoint's, not forgotten.
    skills = _skillset()
    half = RefineConfig(iterations=2, samples=4, keep="best")
    refine_skill(skills, "open_cap", _ScheduledReturnRunner("open_cap", base=base), half, demos=[demo], seed=5,  # type: ignore[arg-type]
                 checkpoint=tmp_path / "resumed.json")  # fmt: skip
    skills = _skillset()
    full = RefineConfig(iterations=4, samples=4, keep="best")
    res = refine_skill(skills, "open_cap", _ScheduledReturnRunner("open_cap", base=base), full, demos=[demo], seed=5,  # type: ignore[arg-type]
                       checkpoint=tmp_path / "resumed.json", resume=True)  # fmt: skip
    assert res.kept_iteration == 1
    np.testing.assert_allclose(skills.dmps["open_cap"].get_params(), means[1])
    with pytest.raises(ConfigError, match=r"refine\.keep.*'last', 'best'"):
        RefineConfig(keep="first")


def test_transferred_final_skills_are_refined_by_their_default_and_open_cap_skills_are_not() -> None:
    from pbhw.learning.step_artifacts import refine_config

    assert refine_config("open_cap", transferred=False) is None
    assert set(TRANSFER_REFINE) == {"turn_dial", "turn_breaker"}  # both transfers are refined
    for task in TRANSFER_REFINE:
        assert refine_config(task, transferred=True) == TRANSFER_REFINE[task]
        assert refine_config(task, transferred=True, iterations=0) is None
        given = refine_config(task, transferred=True, iterations=2, samples=3)
        assert (given.iterations, given.samples, given.abs_std) == (2, 3, TRANSFER_REFINE[task].abs_std)
    assert refine_config("open_cap", transferred=False, iterations=2) == RefineConfig(iterations=2)


def _probed(skills: SkillSet, probe: SkillProbe) -> SkillSequencePolicy:
    from pbhw.learning.skill_refinement import _Probed

    inner = SkillSequencePolicy("baseline1", skills, {"reach": 1.0, "adjust": 1.4, "contact": 0.7})
    return _Probed(inner, probe)  # type: ignore[return-value]


def test_shipped_baseline_artifacts_load_through_pbhw_policy_alone() -> None:
    """In a fresh interpreter that imports only pbhw.policy.interface, load_policy finds the baselines'
    loaders (imported on first use) and every shipped artifact loads for its own task."""
    code = (
        "from pbhw.policy.interface import load_policy\n"
        "for m in ('baseline1', 'baseline2'):\n"
        "    for t in ('open_cap', 'turn_dial', 'turn_breaker'):\n"
        "        p = load_policy(m, t)\n"
        "        assert type(p).__name__ == 'SkillSequencePolicy' and p.name == m and p.skills.task == t\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]
