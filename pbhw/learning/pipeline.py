"""The training pipeline behind ``pbhw train``: per task and method, the skills first (on
turn_dial / turn_breaker only the final one, the rest transferred from open_cap), then the
method, a short check and the artifact ``<out>/<method>/<task>.pt`` + ``.json`` with its training
curve. On a transfer task a blend is open_cap's, its final skill refined in that blend's chain.
The steps in full: docs/training.md; how the shipped policies were trained: docs/experiments.md.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

from pbhw.errors import ConfigError
from pbhw.learning.train_options import TrainOptions
from pbhw.learning.training_run import TrainingRun, config_dict
from pbhw.tasks import SOURCE_TASK, TASKS

TRAIN_METHODS = ("blend-time", "blend-state", "no-blend", "baseline1", "baseline2")
"""Methods ``pbhw train`` trains, in the order ``--method all`` runs them."""

Step = Callable[[TrainingRun, str], dict[str, Any]]
"""A method's training step: (run, task) -> the written artifact's provenance."""


def train_blend_time(run: TrainingRun, task: str) -> dict[str, Any]:
    """blend-time: REPS on the time strategy's θ over the task's skills (transferred off open_cap)."""
    from pbhw.learning.time_blend_training import TimeBlendConfig, train_time_blending

    wall0 = time.perf_counter()
    skills = run.skills(task)
    if task != SOURCE_TASK:
        return transfer_blend(run, "blend-time", task, skills, wall0)
    iterations, samples = run.budget(TimeBlendConfig().iterations)
    cfg = TimeBlendConfig(iterations=iterations, samples=samples)
    durations = _reach_cut_schedule(run, task, skills, "blend-time", cfg.reach_path_fraction)
    durations["adjust"] *= cfg.adjust_scale
    durations["contact"] *= cfg.contact_scale
    with run.progress(f"blend-time {task} (REPS)") as progress:
        out = train_time_blending(
            task, skills.fresh_dmps(), durations, run.runner(task), cfg, seed=run.options.seed,
            checkpoint=run.checkpoint(task, "blend-time.ckpt.json"), resume=run.options.resume, progress=progress,
        )  # fmt: skip
    metrics = run.check(out.policy, task, out.episodes)
    return run.finish(out, metrics, task, wall0, {"config": config_dict(cfg), "prior_durations_s": durations})


def _reach_cut_schedule(run: TrainingRun, task: str, skills: Any, who: str, fraction: float) -> dict[str, float]:
    """The skills' demonstrated durations [s], reach's cut to when the demonstrations' reach had
    covered ``fraction`` of its path (1: as demonstrated, no demonstrations read)."""
    from pbhw.learning.skill_fitting import mean_path_time_s

    durations = dict(skills.durations_s)
    if fraction < 1.0:
        durations["reach"] = mean_path_time_s(run.demonstrations(task, who), "reach", fraction)
    return durations


def _state_blend_teacher(run: TrainingRun, task: str, skills: Any, cfg: Any) -> tuple[Any, dict[str, Any]]:
    """The state blend's imitation teacher and its provenance entry: the hand-over rule, or the
    time strategy at the demonstrated schedule with reach handed over earlier. Not the
    REPS-refined blend-time policy: the two learners stay independent (and can run side by side)."""
    from pbhw.learning.time_blend_training import TimeBlendConfig, time_strategy
    from pbhw.policy.handover_rule import CHAIN, HandoverRule

    if cfg.teacher == "rule":
        if tuple(skills.skills[:3]) != CHAIN[:3] or len(skills.skills) != len(CHAIN):
            raise ConfigError("train.blend-state.teacher", f"the hand-over rule runs {CHAIN}, not {skills.skills}")
        return HandoverRule(cfg.rule), {"kind": "hand-over rule", **config_dict(cfg.rule)}
    durations = _reach_cut_schedule(run, task, skills, "blend-state", cfg.teacher_reach_path_fraction)
    durations["contact"] *= cfg.teacher_contact_scale
    teacher = time_strategy([durations[s] for s in skills.skills], TimeBlendConfig())
    return teacher, {"kind": "time strategy at its sequential prior", "durations_s": durations}


def train_blend_state(run: TrainingRun, task: str) -> dict[str, Any]:
    """blend-state: SAC on s_t after imitating its teacher (transferred off open_cap)."""
    from pbhw.learning.state_blend_training import StateBlendConfig, train_state_blending

    wall0 = time.perf_counter()
    skills = run.skills(task)
    if task != SOURCE_TASK:
        return transfer_blend(run, "blend-state", task, skills, wall0)
    opts, defaults = run.options, StateBlendConfig()
    teacher_kind = defaults.teacher if opts.teacher is None else opts.teacher
    cfg = StateBlendConfig(
        episodes=defaults.episodes if opts.episodes is None else opts.episodes,
        mask=defaults.mask if opts.mask is None else opts.mask,
        teacher=teacher_kind,
        # The schedule teacher's network was trained without what the rule's needs.
        vary_unread=defaults.vary_unread and teacher_kind == "rule",
        closing_window_s=defaults.closing_window_s if teacher_kind == "rule" else 0.0,
    )
    teacher, teacher_doc = _state_blend_teacher(run, task, skills, cfg)
    with run.progress(f"blend-state {task} (SAC)") as progress:
        out = train_state_blending(
            task, skills.fresh_dmps(), teacher, run.runner(task), cfg, seed=opts.seed,
            checkpoint=run.checkpoint(task, "blend-state.ckpt.pt"), resume=opts.resume, progress=progress,
        )  # fmt: skip
    metrics = run.check(out.policy, task, out.episodes)
    return run.finish(out, metrics, task, wall0, {"config": config_dict(cfg), "teacher": teacher_doc})


def transfer_blend(run: TrainingRun, method: str, task: str, skills: Any, wall0: float) -> dict[str, Any]:
    """Transfer (Fig. 3): open_cap's blending strategy, unchanged, over ``task``'s skills; the
    strategy is ``out``'s, else the shipped one, else trained into ``out`` first."""
    from pbhw.policy.blend_policy import BlendPolicy
    from pbhw.policy.interface import PolicyUnavailableError, load_policy

    opts = run.options
    source_dir = opts.input_path(f"{method}/{SOURCE_TASK}.pt").parent.parent
    try:
        source = load_policy(method, SOURCE_TASK, source_dir)
    except PolicyUnavailableError:
        run.say(f"{method} on {task} reuses the {SOURCE_TASK} strategy: training that first")
        TRAINERS[method](run, SOURCE_TASK)
        source = load_policy(method, SOURCE_TASK, opts.out)
    assert isinstance(source, BlendPolicy)
    refined = _refine_final_in_chain(run, method, task, skills, source)
    policy = BlendPolicy(method, task, skills.fresh_dmps(), source.strategy)
    metrics = run.check(policy, task, 0)
    episodes = refined["final_skill_refined_in_chain"]["episodes"] if refined else 0
    prov = run.provenance(wall0, transferred_from=SOURCE_TASK, trained_episodes=episodes,
                          skills=skills.provenance.get("trained_skills"), final_metrics=metrics,
                          **refined)  # fmt: skip
    pt, meta = run.write(method, task, policy.state_dict(), prov)
    run.say(f"wrote {pt} and {meta} ({method}: {SOURCE_TASK} strategy over the {task} skills)")
    return prov


def _refine_final_in_chain(run: TrainingRun, method: str, task: str, skills: Any, source: Any) -> dict[str, Any]:
    """Refine ``skills``' final skill in place in ``method``'s transferred chain
    (:func:`pbhw.learning.presets.in_chain_refine`); returns its provenance entries (none if
    not refined)."""
    from pbhw.learning.presets import in_chain_refine
    from pbhw.learning.skill_fitting import skill_demonstrations
    from pbhw.learning.skill_refinement import refine_skill
    from pbhw.policy.blend_policy import BlendPolicy

    cfg = in_chain_refine(method, task)
    if cfg is None:
        return {}
    final = skills.final_skill
    demos = skill_demonstrations(run.demonstrations(task, method), final)
    with run.progress(f"{method} {task}: {final} (REPS in this chain)") as progress:
        res = refine_skill(
            skills, final, run.runner(task), cfg, demos=demos, seed=run.options.seed,
            checkpoint=run.checkpoint(task, f"{method}.refine.json"), resume=run.options.resume, progress=progress,
            chain=lambda s: BlendPolicy(method, task, s.fresh_dmps(), source.strategy),
        )  # fmt: skip
    return {
        "final_skill_refined_in_chain": {
            "config": config_dict(cfg), "episodes": len(res.curve.rows), "mean_return_per_iteration": res.mean_returns,
            "kl_per_update": res.kl, "kept_iteration": res.kept_iteration, "wall_s": res.wall_s,
        }
    }  # fmt: skip


def train_no_blend_step(run: TrainingRun, task: str) -> dict[str, Any]:
    """no-blend: one DMP fitted to the whole demonstrations, refined by REPS."""
    from pbhw.learning.no_blend_training import NoBlendConfig, fit_monolithic, train_no_blend

    wall0 = time.perf_counter()
    run.skills(task)
    recorded = run.demonstrations(task, "no-blend")
    dmp = fit_monolithic(recorded)
    iterations, samples = run.budget(NoBlendConfig().iterations)
    cfg = NoBlendConfig(iterations=iterations, samples=samples)
    with run.progress(f"no-blend {task} (REPS)") as progress:
        out = train_no_blend(
            task, dmp, run.runner(task), cfg, seed=run.options.seed,
            checkpoint=run.checkpoint(task, "no-blend.ckpt.json"), resume=run.options.resume, progress=progress,
        )  # fmt: skip
    metrics = run.check(out.policy, task, out.episodes)
    return run.finish(out, metrics, task, wall0, {"config": config_dict(cfg), "demonstrations": len(recorded)})


def train_baseline_step(method: str) -> Step:
    """Baseline 1 (the skill set at its demonstrated durations) or 2 (REPS on the trigger
    times), written by :mod:`pbhw.learning.step_artifacts`."""

    def step(run: TrainingRun, task: str) -> dict[str, Any]:
        import json

        from pbhw.learning.step_artifacts import train_baseline1_artifact, train_baseline2_artifact

        run.skills(task)
        opts = run.options
        skills_dir = opts.input_path(f"skills/{task}.pt").parent
        if method == "baseline1":
            path = train_baseline1_artifact(task, seed=opts.seed, skills_dir=skills_dir, policies_dir=opts.out)
        else:
            iterations, samples = run.budget(6)
            path = train_baseline2_artifact(
                task, seed=opts.seed, iterations=iterations, samples=samples, resume=opts.resume,
                skills_dir=skills_dir, policies_dir=opts.out, train_dir=opts.work, workers=opts.worker_count,
            )  # fmt: skip
        prov: dict[str, Any] = json.loads(path.with_suffix(".json").read_text())
        return prov

    return step


TRAINERS: dict[str, Step] = {
    "blend-time": train_blend_time,
    "blend-state": train_blend_state,
    "no-blend": train_no_blend_step,
    "baseline1": train_baseline_step("baseline1"),
    "baseline2": train_baseline_step("baseline2"),
}
"""Each method's training step, by name."""


def expand(value: str, valid: tuple[str, ...], what: str) -> list[str]:
    """``value`` as a list of ``valid`` names (``all``: every one)."""
    if value == "all":
        return list(valid)
    if value not in valid:
        raise ConfigError(f"train.{what}", f"unknown {what} {value!r}; valid: {list(valid)} or 'all'")
    return [value]


def train(tasks: list[str], methods: list[str], options: TrainOptions) -> list[dict[str, Any]]:
    """Train every method on every task (open_cap first: the others transfer from it); returns
    the written artifacts' provenance, in the order trained."""
    for name, values, valid in (("task", tasks, TASKS), ("method", methods, TRAIN_METHODS)):
        for value in values:
            expand(value, valid, name)
    run = TrainingRun(options)
    if options.writes_shipped:
        run.say(f"writing into the shipped policies in {options.out}")
    done = []
    for task in sorted(tasks, key=lambda t: t != SOURCE_TASK):
        for method in methods:
            t0 = time.perf_counter()
            prov = TRAINERS[method](run, task)
            fm = prov.get("final_metrics", {})
            rate, n = fm.get("check_success_rate", math.nan), fm.get("check_trials", 0)
            run.say(f"{method} on {task}: done in {time.perf_counter() - t0:.0f} s; check success {rate:.2f} over {n}")
            done.append(prov)
    if not options.writes_shipped:
        run.say(f"evaluate them with: pbhw eval --policies {options.out} (--task, --method as trained)")
    return done


__all__ = ["TRAINERS", "TRAIN_METHODS", "expand", "train"]
