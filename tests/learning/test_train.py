"""Trained blended policies: artifacts (round trip through ``pbhw.policy.interface.load_policy``, task
mismatch), the training loops on a tiny budget through the real trial protocol (they run,
change the parameters, checkpoint and resume), and the ``pbhw train`` command line."""

from __future__ import annotations

import functools
import json
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from pbhw.errors import ConfigError
from pbhw.evaluation.protocol import ProtocolConfig
from pbhw.learning.state_blend_imitation import geometry_augmented
from pbhw.learning.state_blend_training import StateBlendConfig, train_state_blending
from pbhw.learning.time_blend_training import TimeBlendConfig, sequential_theta, time_strategy, train_time_blending
from pbhw.learning.training_episode import EpisodeRunner, RewardConfig
from pbhw.learning.training_run import TrainingRun
from pbhw.learning.trial_blend_env import ratios_to_action
from pbhw.policy.blend_policy import BlendPolicy, write_artifact
from pbhw.policy.blending import BlendingStrategy, softmax
from pbhw.policy.dmp import DMP
from pbhw.policy.interface import Policy, PolicyArtifactError, PolicyContext, load_policy
from pbhw.policy.no_blend import monolithic_skill, no_blend_policy, policy_state_dict
from pbhw.policy.skill_spec import SKILLS
from pbhw.policy.state_blending import StateBlendingStrategy
from pbhw.policy.time_blending import TimeBlendingStrategy
from pbhw.samples import RobotState
from pbhw.sensing.blending_state import BlendingState, Entry
from pbhw.tasks import task_skills

torch.set_num_threads(1)
TASK = "open_cap"
# A short protocol: the whole trial (move, reset check, policy, retract) is ~2 s of sim time.
SHORT = ProtocolConfig(time_limit_s=0.3, success_hold_s=0.1, min_move_s=0.4, settle_s=0.05, retract_s=0.2)


def _dmps(seed: int = 0, task: str = TASK) -> dict[str, DMP]:
    """The task's skills with small random weights and goals (not trained: for the plumbing)."""
    rng = np.random.default_rng(seed)
    out = {}
    for name in task_skills(task):
        dmp = DMP(SKILLS[name], goals={s: rng.normal(size=3 if s == "f_c" else 4 if s != "p_c" else 2)
                                       for s in SKILLS[name].goal_sources})  # fmt: skip
        dmp.set_params(0.01 * rng.standard_normal(dmp.n_params))
        out[name] = dmp
    return out


def _state(t: float, rng: np.random.Generator) -> BlendingState:
    sizes = {"b_f": 4, "b_n": 4, "f_c": 3, "p_c": 2, "d_f": 3, "d_n": 3}
    entries = {k: Entry(rng.normal(size=n) * (50 if k.startswith("b") else 0.05), 0.0, bool(rng.random() > 0.2))
               for k, n in sizes.items()}  # fmt: skip
    return BlendingState(time_s=t, entries=entries, p_ee_m=np.array([0.5, 0.0, 0.3]))


def _robot(t: float, p: np.ndarray) -> RobotState:
    T = np.eye(4)
    T[:3, 3] = p
    z = np.zeros(7)
    return RobotState(t, t, z, z, z, z, z, T)


def _rollout(policy: Policy, n: int = 30, seed: int = 3) -> np.ndarray:
    """Actions of ``policy`` over a fixed synthetic episode (n steps of 10 ms)."""
    rng = np.random.default_rng(seed)
    policy.reset(PolicyContext(TASK, 0, 0, period_s=0.01))
    out = []
    for i in range(n):
        t = 0.01 * i
        p = np.array([0.5, 0.0, 0.3]) + 0.01 * np.array([np.sin(t), np.cos(t), t])
        action = policy.act(_robot(t, p), _state(t, rng))
        out.append(np.concatenate([action.a_des_m_s2, list(action.ratios.values())]))
    return np.asarray(out)


def _policies() -> dict[str, BlendPolicy]:
    dmps = _dmps()
    durations = [1.0, 0.8, 0.6, 1.2]
    time_pol = BlendPolicy("blend-time", TASK, dmps, time_strategy(durations, TimeBlendConfig(n_bases=6)))
    state_pol = BlendPolicy("blend-state", TASK, _dmps(), StateBlendingStrategy.create(n_primitives=4, seed=5))
    mono = DMP(monolithic_skill(3.6), goals={"b_f": np.ones(4), "b_n": np.ones(4), "f_c": np.ones(3),
                                             "p_c": np.ones(2)})  # fmt: skip
    mono.set_params(0.01 * np.random.default_rng(1).standard_normal(mono.n_params))
    return {"blend-time": time_pol, "blend-state": state_pol, "no-blend": no_blend_policy(TASK, mono)}


@pytest.mark.parametrize("method", ["blend-time", "blend-state", "no-blend"])
def test_artifact_round_trip_through_load_policy(tmp_path: Path, method: str) -> None:
    policy = _policies()[method]
    payload = policy_state_dict(policy) if method == "no-blend" else policy.state_dict()
    pt, meta = write_artifact(tmp_path, method, TASK, payload, {"seed": 7, "command": "test"})
    assert json.loads(meta.read_text())["seed"] == 7
    torch.load(pt, weights_only=True)  # loadable by the safe unpickler
    loaded = load_policy(method, TASK, tmp_path)
    assert isinstance(loaded, Policy) and loaded.name == method
    assert loaded.primitives == policy.primitives
    expected = _rollout(policy)
    got = _rollout(loaded)
    np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-9)
    assert np.all(np.isfinite(expected)) and np.ptp(expected[:, :3], axis=0).max() > 0  # it does move


def test_artifact_of_another_task_is_refused(tmp_path: Path) -> None:
    policy = _policies()["blend-time"]
    write_artifact(tmp_path, "blend-time", TASK, policy.state_dict(), {})
    # Filed under another task's name: the metadata names open_cap.
    (tmp_path / "blend-time" / f"{TASK}.pt").rename(tmp_path / "blend-time" / "turn_dial.pt")
    (tmp_path / "blend-time" / f"{TASK}.json").rename(tmp_path / "blend-time" / "turn_dial.json")
    with pytest.raises(PolicyArtifactError, match="trained for task 'open_cap', not 'turn_dial'"):
        load_policy("blend-time", "turn_dial", tmp_path)
    # The .json edited to say turn_dial while the .pt still holds open_cap's policy.
    meta = tmp_path / "blend-time" / "turn_dial.json"
    meta.write_text(json.dumps({**json.loads(meta.read_text()), "task": "turn_dial"}))
    with pytest.raises(PolicyArtifactError, match="open_cap"):
        load_policy("blend-time", "turn_dial", tmp_path)
    # A policy object refuses a trial of another task.
    with pytest.raises(PolicyArtifactError, match="turn_dial"):
        policy.reset(PolicyContext("turn_dial", 0, 0))
    with pytest.raises(PolicyArtifactError, match="payload is for"):
        write_artifact(tmp_path, "blend-state", TASK, policy.state_dict(), {})


def test_sequential_prior_runs_the_skills_in_order() -> None:
    durations = [1.0, 0.5, 0.5, 1.0]
    strategy = TimeBlendingStrategy(4, 12, 3.0)
    strategy.theta = sequential_theta(strategy, durations, prior_logit=6.0)
    ratios = strategy.ratios_over(np.array([0.25, 1.25, 1.75, 2.9]))
    np.testing.assert_array_equal(ratios.argmax(axis=1), [0, 1, 2, 3])
    assert ratios.max(axis=1).min() > 0.9


def test_ratios_to_action_inverts_the_environment_softmax() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        beta = softmax(rng.normal(size=4))
        a = ratios_to_action(beta, 5.0)
        assert np.all(np.abs(a) < 1)
        np.testing.assert_allclose(softmax(5.0 * a), beta, atol=1e-9)


def test_reward_prefers_short_and_smooth() -> None:
    reward = RewardConfig()
    fast = reward.episode_return(True, 1.0, 3.0, [1.0, 1.0, 1.0])
    slow = reward.episode_return(True, 1.0, 6.0, [1.0, 1.0, 1.0])
    jerky = reward.episode_return(True, 1.0, 3.0, [5.0, 5.0, 5.0])
    fail = reward.episode_return(False, 0.3, 3.0, [1.0, 1.0, 1.0])
    assert fast > slow and fast > jerky and slow > fail and jerky > fail


def test_time_blending_trains_through_the_trial_protocol_and_resumes(tmp_path: Path) -> None:
    runner = EpisodeRunner(TASK, seed=0, protocol=SHORT)
    durations = dict(zip(task_skills(TASK), [1.0, 0.8, 0.6, 1.2], strict=True))
    cfg = TimeBlendConfig(n_bases=4, iterations=1, samples=2)
    prior = time_strategy(list(durations.values()), cfg).theta
    ck = tmp_path / "time.json"
    seen: list[int] = []
    out = train_time_blending(TASK, _dmps(), durations, runner, cfg, seed=1, checkpoint=ck,
                              progress=lambda d, n, r: seen.append(d))  # fmt: skip
    assert out.episodes == 2 and seen == [0, 1, 2]
    assert len(out.curve.rows) == 2 and all(r["cause"] == "timeout" for r in out.curve.rows)
    theta = out.policy.strategy.theta  # type: ignore[attr-defined]
    assert np.abs(theta - prior).max() > 1e-3  # REPS moved the mean
    assert len({r["return"] for r in out.curve.rows}) == 2  # the samples' returns differ (their accelerations)
    assert out.extra["kl_per_update"][0] == pytest.approx(cfg.epsilon, abs=1e-3)
    # Resume into a longer run: the finished iteration is kept, one more is added.
    more = train_time_blending(TASK, _dmps(), durations, runner, TimeBlendConfig(n_bases=4, iterations=2, samples=2),
                               seed=1, checkpoint=ck, resume=True)  # fmt: skip
    assert more.curve.rows[:2] == out.curve.rows and len(more.curve.rows) == 4
    paths = more.curve.save(tmp_path / "curve")
    assert [p.suffix for p in paths] == [".csv", ".json", ".png"] and all(p.stat().st_size > 0 for p in paths)


def test_time_blending_in_two_worker_processes_is_the_same_training(tmp_path: Path) -> None:
    """The batch's episodes on the sim rig, in two spawned workers: the same returns, curve
    and search mean as one process (every episode runs on a fresh rig seeded for its index)."""
    durations = dict(zip(task_skills(TASK), [1.0, 0.8, 0.6, 1.2], strict=True))
    cfg = TimeBlendConfig(n_bases=4, iterations=1, samples=3)
    runners = [EpisodeRunner(TASK, seed=0, protocol=SHORT, workers=w) for w in (1, 2)]
    outs = [train_time_blending(TASK, _dmps(), durations, runner, cfg, seed=1) for runner in runners]
    assert outs[1].curve.rows == outs[0].curve.rows and len({r["return"] for r in outs[0].curve.rows}) == 3
    np.testing.assert_array_equal(outs[1].policy.strategy.theta, outs[0].policy.strategy.theta)  # type: ignore[attr-defined]
    with pytest.raises(ConfigError, match=r"train\.workers"):
        EpisodeRunner(TASK, workers=0)


def test_time_blending_on_a_ray_cluster_is_the_same_training(ray_cluster: str) -> None:
    """``pbhw train --ray``: a REPS batch's episodes on a local Ray cluster, the same returns
    and search mean as one process."""
    from pbhw.learning.training_episode import use_ray

    durations = dict(zip(task_skills(TASK), [1.0, 0.8, 0.6, 1.2], strict=True))
    cfg = TimeBlendConfig(n_bases=4, iterations=1, samples=3)
    local = train_time_blending(TASK, _dmps(), durations, EpisodeRunner(TASK, seed=0, protocol=SHORT), cfg, seed=1)
    use_ray(ray_cluster)
    try:
        on_ray = train_time_blending(TASK, _dmps(), durations, EpisodeRunner(TASK, seed=0, protocol=SHORT), cfg, seed=1)
    finally:
        use_ray(None)
    assert on_ray.curve.rows == local.curve.rows and len({r["return"] for r in local.curve.rows}) == 3
    np.testing.assert_array_equal(on_ray.policy.strategy.theta, local.policy.strategy.theta)  # type: ignore[attr-defined]


class _RecordingTeacher(BlendingStrategy):
    """A time strategy that records every call (time, ratios) and every reset."""

    def __init__(self, inner: TimeBlendingStrategy) -> None:
        self.inner, self.calls, self.resets = inner, [], 0  # type: ignore[var-annotated]

    @property
    def n_primitives(self) -> int:
        return self.inner.n_primitives

    def reset(self) -> None:
        self.resets += 1

    def ratios(self, t_s: float, state: object = None) -> np.ndarray:
        r = self.inner.ratios(t_s)
        self.calls.append((t_s, r))
        return r


def test_state_blending_trains_with_sac_through_the_trial_protocol(tmp_path: Path) -> None:
    runner = EpisodeRunner(TASK, seed=0, protocol=SHORT)
    teacher = _RecordingTeacher(TimeBlendingStrategy(4, 4, 1.0, theta=np.tile([3.0, 0.0, 0.0, 0.0], 4)))
    cfg = StateBlendConfig(teacher_episodes=1, episodes=1, decision_every=5, bc_steps=40, critic_warmup=5)
    ck = tmp_path / "state.pt"
    out = train_state_blending(TASK, _dmps(), teacher, runner, cfg, seed=0, checkpoint=ck)
    # The teacher drove its episode at every policy step (not held between decisions), and what
    # the imitation learnt from is what it chose at each decision step; SAC's episode ran alone.
    t_called = np.array([t for t, _ in teacher.calls])
    assert teacher.resets >= 1 and len(t_called) > 10
    np.testing.assert_allclose(np.diff(t_called), SHORT.policy_period_s, atol=1e-9)
    taught = np.asarray(torch.load(ck, weights_only=True)["teacher_ratios"])
    np.testing.assert_allclose(taught, np.array([r for _, r in teacher.calls[:: cfg.decision_every]]))
    assert out.episodes == 2 and [r["group"] for r in out.curve.rows] == [0, 1]
    assert out.extra["sac_updates"] > 0
    strategy = out.policy.strategy
    assert isinstance(strategy, StateBlendingStrategy)
    fresh = StateBlendingStrategy.create(
        n_primitives=4, seed=0, phases=strategy.phases, closing_window_s=cfg.closing_window_s
    )
    w_new = torch.cat([p.detach().flatten() for p in strategy.actor.parameters()])
    w_old = torch.cat([p.detach().flatten() for p in fresh.actor.parameters()])
    assert float((w_new - w_old).abs().max()) > 1e-3  # imitation + SAC changed the network
    # Imitation learnt the teacher: primitive 0 dominates on the states it visited.
    ck_doc = torch.load(ck, weights_only=True)
    states = np.asarray(ck_doc["teacher_states"])
    assert len(states) > 3
    ratios = np.array([strategy.ratios(0.0, s) for s in states])
    assert ratios[:, 0].mean() > 0.6


def _skillset(task: str, tmp: Path) -> None:
    from pbhw.policy.skill_set import SkillSet

    durations = dict(zip(task_skills(task), [1.0, 0.8, 0.6, 1.2], strict=True))
    SkillSet(task, _dmps(task=task), durations, {"trained_skills": list(durations)}).save(tmp / "skills" / f"{task}.pt")


def test_train_cli_help_and_bad_input(capsys: pytest.CaptureFixture[str]) -> None:
    from pbhw.cli.main import main

    with pytest.raises(SystemExit) as exc:
        main(["train", "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert "--episodes" in text and "--resume" in text and "skills" in text and "transfer" in text
    assert main(["train", "--method", "blend-fancy"]) == 2
    assert "unknown method 'blend-fancy'" in capsys.readouterr().err
    assert main(["train", "--method", "blend-time", "--episodes", "0"]) == 2
    assert "train.episodes" in capsys.readouterr().err


def test_train_check_scores_the_shipped_artifact_on_the_evaluations_starts(tmp_path: Path) -> None:
    """``pbhw train check`` runs the evaluation's start i (run seed --seed) with the artifact:
    the row it writes is that episode, run here directly; a bad count names its field."""
    from pbhw.cli.main import main

    out = tmp_path / "check.json"
    assert main(["train", "check", "--task", TASK, "--method", "baseline1", "--trials", "1", "--workers", "1",
                 "--seed", "3", "--json", str(out)]) == 0  # fmt: skip
    doc = json.loads(out.read_text())
    direct = json.loads(
        json.dumps(EpisodeRunner(TASK, seed=3, eval_starts=True).run(load_policy("baseline1", TASK), 0).to_json())
    )
    assert doc["trials"] == 1 and doc["successes"] == int(direct["success"])
    row = doc["rows"][0]
    assert {k: row[k] for k in row if k != "wall_s"} == {k: direct[k] for k in direct if k != "wall_s"}
    assert main(["train", "check", "--task", TASK, "--method", "baseline1", "--workers", "0"]) == 2


def test_train_cli_trains_then_transfers(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from pbhw.cli.main import main
    from pbhw.learning import presets

    # The transfer alone: the dial's default REPS refinement in the chain (16 x 8 trials on
    # recorded demonstrations) is a training run, not a test.
    monkeypatch.delitem(presets.TRANSFER_REFINE, "turn_dial")
    # The prior's reach is cut where the demonstrations' reach covered reach_path_fraction of
    # its path (one demonstration here, where the CLI records ten); adjust and contact are
    # scaled from their demonstrated durations (here by other scales than the defaults').
    from pbhw.learning import time_blend_training

    faster = functools.partial(TimeBlendConfig, adjust_scale=0.5, contact_scale=0.25)
    monkeypatch.setattr(time_blend_training, "TimeBlendConfig", faster)
    from pbhw.learning.demonstrator import record_demonstrations
    from pbhw.learning.recorded_demonstration import load_demonstrations
    from pbhw.learning.skill_fitting import mean_path_time_s

    record_demonstrations(TASK, n=1, seed=11, out_dir=tmp_path / "demos")
    demos = load_demonstrations(tmp_path / "demos" / TASK)
    monkeypatch.setattr(TrainingRun, "demonstrations", lambda self, task, who: demos)
    _skillset(TASK, tmp_path)
    _skillset("turn_dial", tmp_path)
    common = ["--out", str(tmp_path), "--work", str(tmp_path / "work"), "--check-trials", "0", "--quiet"]
    args = ["train", "--task", TASK, "--method", "blend-time", "--episodes", "2", "--batch", "2", "--seed", "4",
            "--time-limit", "0.3", *common]  # fmt: skip
    assert main(args) == 0
    meta = json.loads((tmp_path / "blend-time" / f"{TASK}.json").read_text())
    prior, cfg = meta["prior_durations_s"], faster()
    assert prior["reach"] == pytest.approx(mean_path_time_s(demos, "reach", cfg.reach_path_fraction))
    assert prior["reach"] < mean_path_time_s(demos, "reach", 1.0)
    scaled = {"adjust": 0.8 * 0.5, "contact": 0.6 * 0.25, "open_cap": 1.2}  # _skillset's durations, scaled
    assert {k: v for k, v in prior.items() if k != "reach"} == pytest.approx(scaled)
    assert meta["config"]["adjust_scale"] == 0.5 and meta["config"]["contact_scale"] == 0.25
    assert meta["seed"] == 4 and meta["training"]["episodes"] == 2 and meta["commit"] and meta["wall_s"] > 0
    assert "pbhw" in meta["command"] or "pytest" in meta["command"]
    for suffix in (".csv", ".json", ".png"):
        assert (tmp_path / "blend-time" / f"{TASK}.curve{suffix}").stat().st_size > 0
    assert (tmp_path / "work" / TASK / "blend-time.ckpt.json").is_file()
    source = load_policy("blend-time", TASK, tmp_path)
    # Transfer: the open_cap strategy, unchanged, over turn_dial's skills; no training episodes.
    assert main(["train", "--task", "turn_dial", "--method", "blend-time", *common]) == 0
    dial = load_policy("blend-time", "turn_dial", tmp_path)
    assert dial.primitives == task_skills("turn_dial")
    assert isinstance(dial, BlendPolicy) and isinstance(source, BlendPolicy)
    np.testing.assert_array_equal(dial.strategy.theta, source.strategy.theta)  # type: ignore[attr-defined]
    dial_meta = json.loads((tmp_path / "blend-time" / "turn_dial.json").read_text())
    assert dial_meta["transferred_from"] == TASK and dial_meta["trained_episodes"] == 0


def test_train_steps_write_into_train_out_not_the_shipped_policies(tmp_path: Path) -> None:
    """``pbhw train --out DIR baseline1`` reads DIR's skills and writes DIR's artifact (the steps
    once ignored --out and overwrote the shipped ones); a bad --mask names the entry."""
    from pbhw.cli.main import main
    from pbhw.policy.interface import default_policies_dir

    shipped = default_policies_dir() / "baseline1" / f"{TASK}.pt"
    before = shipped.read_bytes()
    _skillset(TASK, tmp_path)
    assert main(["train", "--out", str(tmp_path), "baseline1", "--task", TASK]) == 0
    policy = load_policy("baseline1", TASK, tmp_path)
    assert policy.switch_s == {"reach": 1.0, "adjust": 0.8, "contact": 0.6}  # type: ignore[attr-defined]
    assert shipped.read_bytes() == before
    with pytest.raises(ConfigError, match="unknown entry 'b\\^q'"):
        StateBlendConfig(mask="-b^q")
    assert StateBlendConfig(mask="-b^f,-b^r").mask == "-b^f,-b^r"


def test_train_writes_under_out_by_default_and_reads_the_shipped_inputs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """With no --out, ``pbhw train`` writes under ./out/policies, reading the skill sets and the
    open_cap strategy a transfer reuses from the shipped policies, which stay as they were."""
    from pbhw.cli.main import main
    from pbhw.learning import presets
    from pbhw.policy.interface import default_policies_dir

    monkeypatch.chdir(tmp_path)
    # The transfer alone: the dial's REPS refinement in the chain is a training run, not a test.
    monkeypatch.delitem(presets.TRANSFER_REFINE, "turn_dial")
    shipped = default_policies_dir()
    before = {p: p.read_bytes() for p in shipped.rglob("*") if p.is_file()}
    assert main(["train", "--method", "baseline1", "--task", TASK, "--check-trials", "0"]) == 0
    assert "using " + str(shipped / "skills" / f"{TASK}.pt") in capsys.readouterr().err
    assert main(["train", "--method", "blend-time", "--task", "turn_dial", "--check-trials", "0", "--quiet"]) == 0
    assert main(["train", "baseline1", "--task", "turn_dial"]) == 0
    out = tmp_path / "out" / "policies"
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*.pt")) == [
        "baseline1/open_cap.pt", "baseline1/turn_dial.pt", "blend-time/turn_dial.pt",
    ]  # fmt: skip
    for task in (TASK, "turn_dial"):
        mine, theirs = load_policy("baseline1", task, out), load_policy("baseline1", task)
        assert mine.switch_s == theirs.switch_s  # type: ignore[attr-defined]
    dial, source = load_policy("blend-time", "turn_dial", out), load_policy("blend-time", TASK)
    np.testing.assert_array_equal(dial.strategy.theta, source.strategy.theta)  # type: ignore[attr-defined]
    assert {p: p.read_bytes() for p in shipped.rglob("*") if p.is_file()} == before


def test_train_options_name_the_bad_field() -> None:
    from pbhw.learning.train_options import TrainOptions

    assert TrainOptions().out == Path("out/policies") and not TrainOptions().writes_shipped
    for kwargs, field in [
        ({"batch": 1}, "train.batch"), ({"episodes": 0}, "train.episodes"),
        ({"check_trials": -1}, "train.check_trials"),
        ({"time_limit_s": float("nan")}, "train.time_limit_s"), ({"time_limit_s": 0.0}, "train.time_limit_s"),
        ({"teacher": "oracle"}, "train.teacher"), ({"workers": 0}, "train.workers"), ({"seed": 1.5}, "train.seed"),
    ]:  # fmt: skip
        with pytest.raises(ConfigError, match=field.replace(".", "\\.")) as exc:
            TrainOptions(**kwargs)  # type: ignore[arg-type]
        assert exc.value.field == field
    from pbhw.policy.interface import default_policies_dir

    assert TrainOptions(out=default_policies_dir()).writes_shipped


def test_training_starts_are_disjoint_from_the_evaluation_starts() -> None:
    from pbhw.evaluation.protocol import start_position
    from pbhw.rig import resolve_config

    conf = resolve_config("sim", task=TASK, seed=0)
    center, size = np.array(conf.start_cube_center_m), conf.start_cube_size_m
    train = EpisodeRunner(TASK, seed=0).spec(3, "blend-time", "x.h5")
    check = EpisodeRunner(TASK, seed=0, eval_starts=True).spec(3, "blend-time", "x.h5")
    assert check.run_seed == 0 and train.run_seed != check.run_seed
    eval_starts = {tuple(start_position(center, size, 0, i).round(9)) for i in range(100)}
    train_starts = {tuple(start_position(center, size, train.run_seed, i).round(9)) for i in range(100)}
    assert not eval_starts & train_starts
    assert tuple(start_position(center, size, check.run_seed, 3).round(9)) in eval_starts


def test_vector_slice_locates_each_entry_and_its_flag() -> None:
    from pbhw.sensing.blending_state import ENTRIES, SIZES

    entries = {n: Entry(np.arange(SIZES[n], dtype=float) + 10.0 * i, 0.0, n != "p_c") for i, n in enumerate(ENTRIES)}
    vec = BlendingState(0.0, entries).vector()
    for i, name in enumerate(ENTRIES):
        values, flag = BlendingState.vector_slice(name)
        assert vec[flag] == (0.0 if name == "p_c" else 1.0)
        expected = np.zeros(SIZES[name]) if name == "p_c" else np.arange(SIZES[name]) + 10.0 * i
        np.testing.assert_array_equal(vec[values], expected)


def test_geometry_augmentation_pushes_adjusts_near_target_farther_from_its_hand_over() -> None:
    """With ``farther_offset_m``, where the teacher ran adjust each copy's d^n lies farther from
    where adjust handed over to contact than the teacher's did (at most the offset per axis
    away, the label kept); in contact d^n stays exact, and without the offset adjust's does."""
    rng = np.random.default_rng(5)
    n = 40
    states = rng.uniform(-0.2, 0.2, size=(n, BlendingState.size()))
    states[:, -6:] = 1.0
    dn, _ = BlendingState.vector_slice("d_n")
    ratios = np.zeros((n, 4))
    ratios[:10, 0] = ratios[10:30, 1] = ratios[30:, 2] = 1.0  # reach, adjust, contact
    handover = states[30, dn]
    cfg = StateBlendConfig(geometry_copies=6, farther_offset_m=0.1)
    aug_s, aug_r = geometry_augmented(states, ratios, cfg, np.random.default_rng(0))
    np.testing.assert_array_equal(aug_r, np.tile(ratios, (7, 1)))
    before = np.linalg.norm(states[10:30, dn] - handover, axis=1)
    for c in range(1, 7):
        copy = aug_s[c * n : (c + 1) * n]
        moved = copy[10:30, dn] - states[10:30, dn]
        assert np.all(np.abs(moved) <= 0.1) and np.all(np.any(moved != 0, axis=1))
        assert np.all(np.linalg.norm(copy[10:30, dn] - handover, axis=1) >= before)
        np.testing.assert_array_equal(copy[30:, dn], states[30:, dn])
    plain = geometry_augmented(states, ratios, replace(cfg, farther_offset_m=0.0), np.random.default_rng(0))[0]
    np.testing.assert_array_equal(plain.reshape(7, n, -1)[:, 10:, dn], np.tile(states[10:, dn], (7, 1, 1)))


def test_geometry_augmentation_moves_one_plane_per_phase_and_keeps_the_labels() -> None:
    rng = np.random.default_rng(3)
    n = 40
    states = rng.uniform(1.0, 2.0, size=(n, BlendingState.size()))
    states[:, -6:] = 1.0  # all entries valid ...
    dn, dn_flag = BlendingState.vector_slice("d_n")
    states[:5, dn], states[:5, dn_flag] = 0.0, 0.0  # ... but d^n in the first five reach states
    df, df_flag = BlendingState.vector_slice("d_f")
    bf, bf_flag = BlendingState.vector_slice("b_f")
    bn, _ = BlendingState.vector_slice("b_n")
    ratios = np.zeros((n, 4))
    ratios[:20, 0] = 1.0  # reach, then adjust
    ratios[20:, 1] = 1.0
    cfg = StateBlendConfig(geometry_copies=12, geometry_offset_m=0.05, geometry_box_px=30.0)
    aug_s, aug_r = geometry_augmented(states, ratios, cfg, np.random.default_rng(0))
    assert aug_s.shape == (13 * n, states.shape[1]) and np.array_equal(aug_r, np.tile(ratios, (13, 1)))
    np.testing.assert_array_equal(aug_s[:n], states)
    lost = box_lost = 0
    for c in range(1, 13):
        copy = aug_s[c * n : (c + 1) * n]
        moved = copy - states
        # reach: d^n moved by one offset (invalid rows untouched), d^f exact, b^f exact or lost
        # (the far part out of view, its target held: cfg.hold_targets)
        off = moved[5, dn]
        assert np.all(np.abs(off) <= 0.05) and np.any(off != 0)
        np.testing.assert_allclose(moved[5:20, dn], np.tile(off, (15, 1)))
        np.testing.assert_array_equal(copy[:5, dn], 0.0)
        np.testing.assert_array_equal(moved[:20, df], 0.0)
        if copy[0, bf_flag] == 0.0:
            box_lost += 1
            assert np.all(copy[:20, bf] == 0.0) and np.all(copy[:20, bf_flag] == 0.0)
        else:
            np.testing.assert_array_equal(moved[:20, bf], 0.0)
        # after reach: d^n and b^n's centre exact, b^n's size scaled by one factor in [0.5, 1.5] ...
        np.testing.assert_array_equal(moved[20:, dn], 0.0)
        np.testing.assert_array_equal(moved[20:, bn.start : bn.start + 2], 0.0)
        scale = copy[20:, bn.start + 2 : bn.stop] / states[20:, bn.start + 2 : bn.stop]
        assert np.allclose(scale, scale[0, 0]) and 0.5 <= scale[0, 0] <= 1.5
        # ... and the far plane either moved by one offset or lost (zeroed, flags off)
        if copy[20, df_flag] == 0.0:
            lost += 1
            assert np.all(copy[20:, df] == 0.0) and np.all(copy[20:, bf] == 0.0) and np.all(copy[20:, bf_flag] == 0.0)
        else:
            np.testing.assert_allclose(moved[20:, df], np.tile(moved[20, df], (20, 1)))
            assert np.any(moved[20, df] != 0)
    assert 0 < lost < 12 and 0 < box_lost < 12
    unheld = geometry_augmented(states, ratios, replace(cfg, hold_targets=False), np.random.default_rng(0))[0]
    assert np.all(unheld[:, bf_flag].reshape(13, n)[:, :20] == 1.0)  # without the hold, reach keeps b^f
    assert geometry_augmented(states, ratios, StateBlendConfig(geometry_copies=0), rng)[0].shape == states.shape
    with pytest.raises(ConfigError, match="geometry"):
        StateBlendConfig(geometry_copies=-1)
    with pytest.raises(ConfigError, match="teacher_reach_path_fraction"):
        StateBlendConfig(teacher_reach_path_fraction=0.0)
    for bad in (0.0, 1.5, float("nan")):
        with pytest.raises(ConfigError, match=r"blend-time\.reach_path_fraction.*\(0, 1\]"):
            TimeBlendConfig(reach_path_fraction=bad)
    for bad_scale in (0.0, 4.5, float("nan")):
        with pytest.raises(ConfigError, match=r"teacher_contact_scale.*\(0, 4\]"):
            StateBlendConfig(teacher_contact_scale=bad_scale)
        for field_name in ("adjust_scale", "contact_scale"):
            with pytest.raises(ConfigError, match=rf"train\.blend-time\.{field_name}.*\(0, 4\]"):
                TimeBlendConfig(**{field_name: bad_scale})
    with pytest.raises(ConfigError, match=r"train\.blend-state\.teacher: must be one of \('schedule', 'rule'\)"):
        StateBlendConfig(teacher="oracle")


def test_shipped_state_blend_was_trained_with_the_defaults_it_documents() -> None:
    """The shipped blend-state artifacts record the config and teacher they were trained with:
    the current :class:`StateBlendConfig` defaults (seed aside), the hand-over rule at its
    defaults as the teacher, the network seeing the phases and |d^n|'s closing speed over the
    rule's window, and the transfers' final skills refined in the state blend's own chain,
    with the search :data:`REFINED_IN_CHAIN` gives it."""
    from pbhw.learning.presets import in_chain_refine
    from pbhw.policy.handover_rule import HandoverRuleConfig
    from pbhw.policy.interface import default_policies_dir

    root = default_policies_dir()
    meta = json.loads((root / "blend-state" / f"{TASK}.json").read_text())
    defaults = asdict(StateBlendConfig())
    recorded = meta["config"]
    assert {**recorded, "sac": None} == {**defaults, "sac": None}
    assert {**recorded["sac"], "seed": None} == {**defaults["sac"], "seed": None}
    assert defaults["teacher"] == "rule" and defaults["closing_window_s"] == HandoverRuleConfig().window_s
    assert meta["teacher"] == {"kind": "hand-over rule", **asdict(HandoverRuleConfig())}
    strategy = load_policy("blend-state", TASK).strategy
    assert strategy.phases  # type: ignore[attr-defined]
    assert strategy.observe.closing_window_s == defaults["closing_window_s"]  # type: ignore[attr-defined]
    for task in ("turn_dial", "turn_breaker"):
        transfer = json.loads((root / "blend-state" / f"{task}.json").read_text())
        assert transfer["transferred_from"] == TASK
        refined = transfer["final_skill_refined_in_chain"]
        cfg = asdict(in_chain_refine("blend-state", task))
        assert refined["config"] == cfg and refined["episodes"] == cfg["iterations"] * cfg["samples"]


def test_shipped_time_blend_was_trained_with_the_defaults_it_documents() -> None:
    """The shipped blend-time open_cap artifact records the current :class:`TimeBlendConfig`
    defaults and the prior they give over the shipped skill set (reach cut, adjust and contact
    scaled), and its dial and breaker transfers run its θ unchanged, their final skills refined
    in the time blend's own chain with the search :data:`REFINED_IN_CHAIN` gives it."""
    from pbhw.learning.presets import in_chain_refine
    from pbhw.policy.interface import default_policies_dir
    from pbhw.policy.skill_set import load_skills, shipped_skills_dir

    root, cfg = default_policies_dir(), asdict(TimeBlendConfig())
    meta = json.loads((root / "blend-time" / f"{TASK}.json").read_text())
    assert {**cfg, **meta["config"]} == cfg  # fields added since it was trained are at their defaults
    assert meta["training"]["episodes"] == cfg["iterations"] * cfg["samples"]
    demonstrated = load_skills(shipped_skills_dir() / f"{TASK}.pt", TASK).durations_s
    prior = meta["prior_durations_s"]
    assert prior["reach"] < demonstrated["reach"]
    assert prior["adjust"] == pytest.approx(demonstrated["adjust"] * cfg["adjust_scale"])
    assert prior["contact"] == pytest.approx(demonstrated["contact"] * cfg["contact_scale"])
    assert prior[TASK] == pytest.approx(demonstrated[TASK])
    source = load_policy("blend-time", TASK)
    assert isinstance(source, BlendPolicy)
    for task in ("turn_dial", "turn_breaker"):
        transfer = json.loads((root / "blend-time" / f"{task}.json").read_text())
        assert transfer["transferred_from"] == TASK
        refined = transfer["final_skill_refined_in_chain"]
        refine_cfg = asdict(in_chain_refine("blend-time", task))
        assert refined["config"] == refine_cfg
        assert refined["episodes"] == refine_cfg["iterations"] * refine_cfg["samples"]
        policy = load_policy("blend-time", task)
        assert isinstance(policy, BlendPolicy)
        np.testing.assert_array_equal(policy.strategy.theta, source.strategy.theta)  # type: ignore[attr-defined]


def test_imitation_copies_vary_what_the_rule_does_not_read() -> None:
    """With ``vary_unread`` each copy's f_c changes where the teacher ran the final skill (and only
    there), and reach's phase, past reach, drops to one draw per copy in [0.4, 1] where it was
    higher; reach's own rows, the other phases and the labels stay. Off, both stay exact."""
    rng = np.random.default_rng(2)
    n, size = 30, BlendingState.size()
    states = np.concatenate([rng.uniform(-1.0, 1.0, (n, size)), np.ones((n, 4))], axis=1)
    states[:, size - 6 : size] = 1.0
    states[10:, size] = 0.97  # reach's phase, frozen once reach is past
    states[:10, size] = np.linspace(1.0, 0.97, 10)
    fc, _ = BlendingState.vector_slice("f_c")
    ratios = np.zeros((n, 4))
    ratios[:10, 0] = ratios[10:20, 1] = ratios[20:, 3] = 1.0  # reach, adjust, the final skill
    cfg = StateBlendConfig(geometry_copies=6, farther_offset_m=0.0, vary_unread=True)
    aug_s, aug_r = geometry_augmented(states, ratios, cfg, np.random.default_rng(0))
    plain = geometry_augmented(states, ratios, replace(cfg, vary_unread=False), np.random.default_rng(0))[0]
    np.testing.assert_array_equal(aug_r, np.tile(ratios, (7, 1)))
    np.testing.assert_array_equal(plain[:, fc], np.tile(states[:, fc], (7, 1)))
    np.testing.assert_array_equal(plain[:, size], np.tile(states[:, size], 7))
    lowered = 0
    for c in range(1, 7):
        copy = aug_s[c * n : (c + 1) * n]
        np.testing.assert_array_equal(copy[:20, fc], states[:20, fc])
        assert np.all(np.abs(copy[20:, fc] - states[20:, fc]).max(axis=1) > 1e-3)
        assert np.all(np.abs(copy[20:, fc]) <= 3 * np.sqrt(3) + 8.0)
        np.testing.assert_array_equal(copy[:10, size], states[:10, size])
        past = copy[10:, size]
        assert np.all(past == past[0]) and 0.4 <= past[0] <= 0.97
        lowered += past[0] < 0.97
        np.testing.assert_array_equal(copy[:, size + 1 :], states[:, size + 1 :])
    assert lowered >= 4
