"""``pbhw train``: the training pipeline, per skill set, per method, per task.

The skills first (on turn_dial / turn_breaker only the final one, the rest transferred from
open_cap), then the method, a short check and the artifact <out>/<method>/<task>.pt + .json with
its training curve; or one STEP alone. On a transfer task a blend is open_cap's, its final skill
refined in that blend's chain. How the shipped policies were trained: docs/experiments.md.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pbhw.errors import ConfigError
from pbhw.tasks import TASKS

if TYPE_CHECKING:
    from pbhw.learning.skill_refinement import RefineConfig

TRAIN_METHODS = ("blend-time", "blend-state", "no-blend", "baseline1", "baseline2")
"""Methods ``pbhw train`` trains, in the order ``--method all`` runs them."""
SOURCE_TASK = "open_cap"
"""The task whose skills (reach, adjust, contact) and blending strategies are transferred."""
DEMOS_DIR = Path("out/demonstrations")
"""Where the scripted demonstrations are recorded (shared with ``pbhw train skills``)."""


# --------------------------------------------------------------------------- progress


@contextmanager
def _progress_bar(label: str, quiet: bool) -> Iterator[Callable[[int, int, Any], None]]:
    """A rich progress bar over episodes with the live success count; yields the callback
    the trainers call as (done, total, last result)."""
    if quiet:
        yield lambda done, total, result: None
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    successes = [0, 0]
    with Progress(
        TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(), transient=False,
    ) as bar:  # fmt: skip
        job = bar.add_task(label, total=None, info="")

        def update(done: int, total: int, result: Any) -> None:
            if result is not None:
                successes[0] += int(result.success)
                successes[1] += 1
            info = f"successes {successes[0]}/{successes[1]}" if successes[1] else ""
            if result is not None:
                info += f"  last: {'ok' if result.success else result.cause} R={result.ret:+.2f}"
            bar.update(job, total=total, completed=done, info=info)

        yield update


# --------------------------------------------------------------------------- steps


def skills_path(out: Path, task: str) -> Path:
    return out / "skills" / f"{task}.pt"


def ensure_skills(task: str, args: argparse.Namespace) -> Any:
    """The task's skill set from ``<out>/skills``, trained first if missing (open_cap's first
    for the other tasks, whose reach / adjust / contact it provides)."""
    from pbhw.cli.train_skills import train_skill_set, worker_count
    from pbhw.policy.skill_set import load_skills

    path = skills_path(args.out, task)
    if not path.is_file():
        if task != SOURCE_TASK:
            ensure_skills(SOURCE_TASK, args)
        _say(args, f"skills: training the {task} skill set into {path.parent}")
        train_skill_set(task, seed=args.seed, demos_dir=DEMOS_DIR, skills_dir=path.parent, workers=worker_count(args))
    return load_skills(path, task)


def _say(args: argparse.Namespace, text: str) -> None:
    if not args.quiet:
        print(f"[pbhw train] {text}", file=sys.stderr)


def _runner(task: str, args: argparse.Namespace) -> Any:
    from pbhw.cli.train_skills import worker_count
    from pbhw.evaluation.protocol import ProtocolConfig
    from pbhw.learning.training_episode import EpisodeRunner

    return EpisodeRunner(
        task, seed=args.seed, protocol=ProtocolConfig(time_limit_s=args.time_limit), workers=worker_count(args)
    )


def _check(policy: Any, task: str, args: argparse.Namespace, first_index: int) -> dict[str, Any]:
    """Final metrics of ``policy``: ``--check-trials`` episodes on training starts after the
    training ones (indices from ``first_index``)."""
    runner = _runner(task, args)
    results = []
    with _progress_bar(f"{policy.name} {task} check", args.quiet) as progress:
        progress(0, args.check_trials, None)
        jobs = [(first_index + i, policy) for i in range(args.check_trials)]
        for result, _ in runner.run_batch(jobs, _same):
            results.append(result)
            progress(len(results), args.check_trials, result)
    if not results:
        return {"check_trials": 0}
    from pbhw.learning.training_episode import TRAIN_SEED_OFFSET

    ok = [r for r in results if r.success]
    last = first_index + len(results) - 1
    return {
        "check_trials": len(results),
        "check_starts": f"run seed {TRAIN_SEED_OFFSET + args.seed}, trials {first_index}..{last}",
        "check_success_rate": len(ok) / len(results),
        "check_duration_mean_s": float(np.mean([r.duration_s for r in ok])) if ok else math.nan,
        "check_max_accel_mean_m_s2": np.mean([r.max_accel_m_s2 for r in results], axis=0).round(4).tolist(),
        "check_causes": sorted({r.cause for r in results if r.cause}),
    }


def _provenance(args: argparse.Namespace, wall0: float, **extra: Any) -> dict[str, Any]:
    from pbhw.provenance import git_commit, invocation

    return {"command": invocation(), "seed": args.seed, "commit": git_commit(),
            "wall_s": round(time.perf_counter() - wall0, 1), **extra}  # fmt: skip


def _save_curve(curve: Any, args: argparse.Namespace, method: str, task: str) -> list[str]:
    paths = curve.save(args.out / method / f"{task}.curve")
    return [str(p.relative_to(args.out)) for p in paths]


def _budget(args: argparse.Namespace, default_iterations: int) -> tuple[int, int]:
    """(iterations, samples) for REPS: ``--episodes`` split into batches of ``--batch``."""
    samples = args.batch
    iterations = default_iterations if args.episodes is None else max(1, math.ceil(args.episodes / samples))
    return iterations, samples


def train_blend_time(task: str, args: argparse.Namespace) -> dict[str, Any]:
    from pbhw.learning.time_blend_training import TimeBlendConfig, train_time_blending

    wall0 = time.perf_counter()
    skills = ensure_skills(task, args)
    if task != SOURCE_TASK:
        return transfer_blend("blend-time", task, skills, args, wall0)
    iterations, samples = _budget(args, TimeBlendConfig().iterations)
    cfg = TimeBlendConfig(iterations=iterations, samples=samples)
    durations = _reach_cut_schedule(task, skills, args, "blend-time", cfg.reach_path_fraction)
    durations["adjust"] *= cfg.adjust_scale
    durations["contact"] *= cfg.contact_scale
    with _progress_bar(f"blend-time {task} (REPS)", args.quiet) as progress:
        out = train_time_blending(
            task, skills.fresh_dmps(), durations, _runner(task, args), cfg, seed=args.seed,
            checkpoint=args.work / task / "blend-time.ckpt.json", resume=args.resume, progress=progress,
        )  # fmt: skip
    metrics = _check(out.policy, task, args, out.episodes)
    return _finish(out, metrics, task, args, wall0, {"config": _asdict(cfg), "prior_durations_s": durations})


def _reach_cut_schedule(
    task: str, skills: Any, args: argparse.Namespace, who: str, fraction: float
) -> dict[str, float]:
    """The skills' demonstrated durations [s], reach's cut to when the demonstrations' reach had
    covered ``fraction`` of its path (1: as demonstrated, no demonstrations read)."""
    from pbhw.learning.skill_fitting import mean_path_time_s

    durations = dict(skills.durations_s)
    if fraction < 1.0:
        durations["reach"] = mean_path_time_s(_demonstrations(task, args, who), "reach", fraction)
    return durations


def train_blend_state(task: str, args: argparse.Namespace) -> dict[str, Any]:
    from pbhw.learning.state_blend_training import StateBlendConfig, train_state_blending
    from pbhw.learning.time_blend_training import TimeBlendConfig, time_strategy
    from pbhw.policy.blending import BlendingStrategy
    from pbhw.policy.handover_rule import CHAIN, HandoverRule

    wall0 = time.perf_counter()
    skills = ensure_skills(task, args)
    if task != SOURCE_TASK:
        return transfer_blend("blend-state", task, skills, args, wall0)
    defaults = StateBlendConfig()
    teacher_kind = defaults.teacher if args.teacher is None else args.teacher
    cfg = StateBlendConfig(
        episodes=defaults.episodes if args.episodes is None else args.episodes,
        mask=defaults.mask if args.mask is None else args.mask,
        teacher=teacher_kind,
        # The schedule teacher's network was trained without what the rule's needs.
        vary_unread=defaults.vary_unread and teacher_kind == "rule",
        closing_window_s=defaults.closing_window_s if teacher_kind == "rule" else 0.0,
    )
    # The imitation teacher (StateBlendConfig.teacher) is not the REPS-refined blend-time
    # policy: the two learners stay independent (and can run side by side).
    teacher: BlendingStrategy
    if cfg.teacher == "rule":
        if tuple(skills.skills[:3]) != CHAIN[:3] or len(skills.skills) != len(CHAIN):
            raise ConfigError("train.blend-state.teacher", f"the hand-over rule runs {CHAIN}, not {skills.skills}")
        teacher = HandoverRule(cfg.rule)
        teacher_doc: dict[str, Any] = {"kind": "hand-over rule", **_asdict(cfg.rule)}
    else:  # the time strategy at the demonstrated schedule, reach handed over earlier
        durations = _reach_cut_schedule(task, skills, args, "blend-state", cfg.teacher_reach_path_fraction)
        durations["contact"] *= cfg.teacher_contact_scale
        teacher = time_strategy([durations[s] for s in skills.skills], TimeBlendConfig())
        teacher_doc = {"kind": "time strategy at its sequential prior", "durations_s": durations}
    with _progress_bar(f"blend-state {task} (SAC)", args.quiet) as progress:
        out = train_state_blending(
            task, skills.fresh_dmps(), teacher, _runner(task, args), cfg, seed=args.seed,
            checkpoint=args.work / task / "blend-state.ckpt.pt", resume=args.resume, progress=progress,
        )  # fmt: skip
    metrics = _check(out.policy, task, args, out.episodes)
    return _finish(out, metrics, task, args, wall0, {"config": _asdict(cfg), "teacher": teacher_doc})


def transfer_blend(method: str, task: str, skills: Any, args: argparse.Namespace, wall0: float) -> dict[str, Any]:
    """Transfer (Fig. 3): open_cap's blending strategy, unchanged, over ``task``'s skills."""
    from pbhw.policy.blend_policy import BlendPolicy, write_artifact
    from pbhw.policy.interface import PolicyUnavailableError, load_policy

    try:
        source = load_policy(method, SOURCE_TASK, args.out)
    except PolicyUnavailableError:
        _say(args, f"{method} on {task} reuses the {SOURCE_TASK} strategy: training that first")
        TRAINERS[method](SOURCE_TASK, args)
        source = load_policy(method, SOURCE_TASK, args.out)
    assert isinstance(source, BlendPolicy)
    refined = _refine_final_in_chain(method, task, skills, source, args)
    policy = BlendPolicy(method, task, skills.fresh_dmps(), source.strategy)
    metrics = _check(policy, task, args, 0)
    episodes = refined["final_skill_refined_in_chain"]["episodes"] if refined else 0
    prov = _provenance(args, wall0, transferred_from=SOURCE_TASK, trained_episodes=episodes,
                       skills=skills.provenance.get("trained_skills"), final_metrics=metrics,
                       **refined)  # fmt: skip
    pt, meta = write_artifact(args.out, method, task, policy.state_dict(), prov)
    _say(args, f"wrote {pt} and {meta} ({method}: {SOURCE_TASK} strategy over the {task} skills)")
    return prov


REFINED_IN_CHAIN: dict[str, dict[str, Any]] = {
    "blend-time": {"keep": "best", "iterations": 12, "samples": 16, "epsilon": 0.3},
    "blend-state": {"keep": "best"},
}
"""Transfers whose final skill is REPS-refined again in their own chain: the task's
:data:`pbhw.learning.skill_refinement.TRANSFER_REFINE` entry with the fields named here replaced
(:class:`pbhw.learning.skill_refinement.RefineConfig`). The skill set's final skill was refined in
baseline 1's chain, and each blend hands over at its own height and time; the press is learnt
for the chain it is refined in, so the unrefined skill fails in a blend's chain. ``keep="best"``
because the press term can lead the search past where presses start to fail; the time blend's
search takes smaller steps over larger batches because its final skills start above the object.
The batch-by-batch figures: docs/experiments.md, section "Training the shipped policies: what
was tried"."""


def in_chain_refine(method: str, task: str) -> RefineConfig | None:
    """The :class:`pbhw.learning.skill_refinement.RefineConfig` of ``method``'s transfer to ``task``
    (:data:`REFINED_IN_CHAIN`), or None where its final skill is not refined in its chain."""
    from pbhw.learning.skill_refinement import TRANSFER_REFINE

    cfg = TRANSFER_REFINE.get(task)
    if method not in REFINED_IN_CHAIN or cfg is None:
        return None
    return replace(cfg, **REFINED_IN_CHAIN[method])


def _refine_final_in_chain(
    method: str, task: str, skills: Any, source: Any, args: argparse.Namespace
) -> dict[str, Any]:
    """Refine ``skills``' final skill in place in ``method``'s transferred chain (see
    :data:`REFINED_IN_CHAIN`); returns its provenance entries (none if not refined)."""
    from pbhw.learning.skill_fitting import skill_demonstrations
    from pbhw.learning.skill_refinement import refine_skill
    from pbhw.policy.blend_policy import BlendPolicy

    cfg = in_chain_refine(method, task)
    if cfg is None:
        return {}
    final = skills.final_skill
    demos = skill_demonstrations(_demonstrations(task, args, method), final)
    with _progress_bar(f"{method} {task}: {final} (REPS in this chain)", args.quiet) as progress:
        res = refine_skill(
            skills, final, _runner(task, args), cfg, demos=demos, seed=args.seed,
            checkpoint=args.work / task / f"{method}.refine.json", resume=args.resume, progress=progress,
            chain=lambda s: BlendPolicy(method, task, s.fresh_dmps(), source.strategy),
        )  # fmt: skip
    return {
        "final_skill_refined_in_chain": {
            "config": _asdict(cfg), "episodes": len(res.curve.rows), "mean_return_per_iteration": res.mean_returns,
            "kl_per_update": res.kl, "kept_iteration": res.kept_iteration, "wall_s": res.wall_s,
        }
    }  # fmt: skip


def _asdict(cfg: Any) -> dict[str, Any]:
    from dataclasses import asdict

    return asdict(cfg)


def _finish(
    out: Any, metrics: dict[str, Any], task: str, args: argparse.Namespace, wall0: float, extra: dict[str, Any]
) -> dict[str, Any]:
    from pbhw.policy.blend_policy import write_artifact
    from pbhw.policy.no_blend import policy_state_dict

    method = out.policy.name
    curve = out.curve
    rates = curve.success_rate(10)
    training = {
        "episodes": out.episodes,
        "training_wall_s": round(out.wall_s, 1),
        "success_rate_last10": rates[-1] if rates else math.nan,
        "per_batch_success": [round(g[2], 3) for g in curve.group_success()],
        **{k: v for k, v in out.extra.items() if isinstance(v, int | float | list)},
    }
    files = _save_curve(curve, args, method, task)
    prov = _provenance(args, wall0, training=training, final_metrics=metrics, curve=files, **extra)
    payload = policy_state_dict(out.policy) if method == "no-blend" else out.policy.state_dict()
    pt, meta = write_artifact(args.out, method, task, payload, prov)
    _say(args, f"wrote {pt}, {meta} and the curve {files[0]}")
    return prov


def _demonstrations(task: str, args: argparse.Namespace, who: str) -> Any:
    """The task's successful demonstrations in ``out/demonstrations/<task>``, recorded first
    (10, seeded) when there are none."""
    from pbhw.learning.demonstrator import record_demonstrations
    from pbhw.learning.recorded_demonstration import load_demonstrations

    demos_dir = DEMOS_DIR / task
    if not sorted(demos_dir.glob("demo_*.h5")):
        _say(args, f"{who}: recording the {task} demonstrations into {demos_dir}")
        record_demonstrations(task, n=10, seed=args.seed, out_dir=demos_dir.parent)
    recorded = load_demonstrations(demos_dir)
    if not recorded:
        raise ConfigError(f"train.{who}", f"no successful demonstrations in {demos_dir}")
    return recorded


def train_no_blend_step(task: str, args: argparse.Namespace) -> dict[str, Any]:
    from pbhw.learning.no_blend_training import NoBlendConfig, fit_monolithic, train_no_blend

    wall0 = time.perf_counter()
    ensure_skills(task, args)
    recorded = _demonstrations(task, args, "no-blend")
    dmp = fit_monolithic(recorded)
    iterations, samples = _budget(args, NoBlendConfig().iterations)
    cfg = NoBlendConfig(iterations=iterations, samples=samples)
    with _progress_bar(f"no-blend {task} (REPS)", args.quiet) as progress:
        out = train_no_blend(
            task, dmp, _runner(task, args), cfg, seed=args.seed, checkpoint=args.work / task / "no-blend.ckpt.json",
            resume=args.resume, progress=progress,
        )  # fmt: skip
    metrics = _check(out.policy, task, args, out.episodes)
    return _finish(out, metrics, task, args, wall0, {"config": _asdict(cfg), "demonstrations": len(recorded)})


def train_baseline(method: str) -> Callable[[str, argparse.Namespace], dict[str, Any]]:
    """The baseline steps, delegated to :mod:`pbhw.cli.train_skills` (the skills engineer's)."""

    def step(task: str, args: argparse.Namespace) -> dict[str, Any]:
        import json

        from pbhw.cli import train_skills as train_skills_cli

        ensure_skills(task, args)
        common = {"seed": args.seed, "skills_dir": args.out / "skills", "policies_dir": args.out}
        if method == "baseline1":
            path = train_skills_cli.train_baseline1_artifact(task, **common)
        else:
            iterations, samples = _budget(args, 6)
            path = train_skills_cli.train_baseline2_artifact(
                task,
                iterations=iterations,
                samples=samples,
                resume=args.resume,
                train_dir=args.work,
                workers=train_skills_cli.worker_count(args),
                **common,
            )
        prov: dict[str, Any] = json.loads(Path(path).with_suffix(".json").read_text())
        return prov

    return step


TRAINERS: dict[str, Callable[[str, argparse.Namespace], dict[str, Any]]] = {
    "blend-time": train_blend_time,
    "blend-state": train_blend_state,
    "no-blend": train_no_blend_step,
    "baseline1": train_baseline("baseline1"),
    "baseline2": train_baseline("baseline2"),
}


# --------------------------------------------------------------------------- the command


def _expand(value: str, valid: tuple[str, ...], what: str) -> list[str]:
    if value == "all":
        return list(valid)
    if value not in valid:
        raise ConfigError(f"train.{what}", f"unknown {what} {value!r}; valid: {list(valid)} or 'all'")
    return [value]


def _cmd_train(args: argparse.Namespace) -> int:
    """Run ``pbhw train`` (the module docstring is its ``--help``): skills, then the method, a
    short check and the artifact, each step reusing what an earlier one left in ``--out``
    (default: the shipped ``pbhw/policies``). The steps in full: docs/training.md."""
    from pbhw.policy.interface import default_policies_dir

    args.out = Path(args.out) if args.out is not None else default_policies_dir()
    args.work = Path(args.work)
    if args.episodes is not None and args.episodes < 1:
        raise ConfigError("train.episodes", f"must be >= 1, got {args.episodes}")
    if args.batch < 2:
        raise ConfigError("train.batch", f"REPS needs at least 2 episodes per update, got {args.batch}")
    if args.check_trials < 0:
        raise ConfigError("train.check_trials", f"must be >= 0, got {args.check_trials}")
    tasks = _expand(args.task, TASKS, "task")
    # open_cap first: the other tasks transfer from it.
    tasks.sort(key=lambda t: t != SOURCE_TASK)
    if args.method is None:
        raise ConfigError("train.method", f"give --method ({'|'.join(TRAIN_METHODS)}|all), or a STEP (skills, ...)")
    methods = _expand(args.method, TRAIN_METHODS, "method")
    import torch

    torch.set_num_threads(max(1, args.threads))
    for task in tasks:
        for method in methods:
            t0 = time.perf_counter()
            prov = TRAINERS[method](task, args)
            fm = prov.get("final_metrics", {})
            _say(args, f"{method} on {task}: done in {time.perf_counter() - t0:.0f} s; "
                       f"check success {fm.get('check_success_rate', math.nan):.2f} "
                       f"over {fm.get('check_trials', 0)}")  # fmt: skip
    return 0


def add_train_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``pbhw train`` on the CLI's sub-parsers."""
    train = subparsers.add_parser(
        "train",
        help="train skills, blending strategies, baselines (per task, per method); write the policy artifacts",
        description=__doc__.split("\n\n", 1)[1] if __doc__ else None,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    train.add_argument("--task", default=SOURCE_TASK, help=f"{'|'.join(TASKS)}|all (default {SOURCE_TASK})")
    train.add_argument("--method", default=None, help=f"{'|'.join(TRAIN_METHODS)}|all")
    train.add_argument("--seed", type=int, default=0, help="seed of demonstrations, starts, learners (default 0)")
    train.add_argument("--episodes", type=int, default=None,
                       help="the method's training episodes (default: its own; REPS: whole batches; blend-state: "
                       "after the teacher's)")  # fmt: skip
    train.add_argument("--batch", type=int, default=8, help="episodes per REPS update (default 8)")
    train.add_argument("--check-trials", type=int, default=10,
                       help="check episodes, held-out training starts (default 10)")  # fmt: skip
    train.add_argument("--time-limit", type=float, default=10.0, help="policy time limit per episode [s] (default 10)")
    train.add_argument("--ablation", dest="mask", default=None, metavar="MASK",
                       help="blend-state: the s_t entries its network sees, as pbhw eval --ablation: all, "
                       "'b^f,f_c,p_c' or '-p_c' (default: the StateBlendConfig's)")  # fmt: skip
    train.add_argument("--teacher", default=None, choices=("schedule", "rule"),
                       help="blend-state: imitate the hand-over rule (default) or the time strategy at the "
                       "demonstrated schedule")  # fmt: skip
    train.add_argument("--out", default=None, metavar="DIR",
                       help="policies folder: skills and artifacts (default: the shipped pbhw/policies)")  # fmt: skip
    train.add_argument("--work", default="out/train", metavar="DIR",
                       help="checkpoints and demonstrations (default out/train)")  # fmt: skip
    train.add_argument("--resume", action="store_true", help="continue from the checkpoints in --work")
    train.add_argument("--workers", type=int, default=None, metavar="N",
                       help="processes for REPS batches and the check (default: one per CPU; the artifacts "
                       "do not depend on it)")  # fmt: skip
    train.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    train.add_argument("--quiet", action="store_true", help="no progress bars")
    train.set_defaults(func=_cmd_train)
    steps = train.add_subparsers(dest="train_step", metavar="STEP", required=False,
                                 help="one step alone (see STEP --help)")  # fmt: skip
    _add_step_parsers(steps)
    return train


def _add_step_parsers(steps: Any) -> None:
    """The skill and baseline steps of :mod:`pbhw.cli.train_skills` as sub-commands, and
    ``check``."""
    from pbhw.cli.train_skills import add_parsers

    add_parsers(steps)
    check = steps.add_parser(
        "check",
        help="score a trained policy on the evaluation's starts",
        description="Run the evaluation's trial protocol on the evaluation's starts (as `pbhw eval --seed S`) "
        "with the shipped (or --policies) artifact; a trial that ends in an arm error the protocol cannot recover "
        "from counts as a failure (cause 'crash') instead of ending the run. Prints and writes the Table II figures.",
    )
    check.add_argument("--task", default=SOURCE_TASK, choices=TASKS)
    check.add_argument("--method", required=True, choices=TRAIN_METHODS)
    check.add_argument("--trials", type=int, default=25, help="trials 0..N-1 (default 25)")
    check.add_argument("--seed", type=int, default=0, help="the evaluation's run seed (default 0)")
    check.add_argument("--workers", type=int, default=None, help="worker processes (default: one per CPU)")
    check.add_argument("--policies", default=None, metavar="DIR", help="artifacts (default: the shipped ones)")
    check.add_argument("--json", type=Path, default=None, help="also write the figures and per-trial rows here")
    check.set_defaults(func=_cmd_check)


def _same(policy: Any) -> Any:
    return policy


def _cmd_check(args: argparse.Namespace) -> int:
    import json

    from pbhw.cli.train_skills import worker_count
    from pbhw.evaluation.metrics import TrialOutcome, summarize
    from pbhw.learning.training_episode import EpisodeRunner
    from pbhw.policy.interface import load_policy

    if args.trials < 1:
        raise ConfigError("train.check.trials", f"must be >= 1, got {args.trials}")
    policy = load_policy(args.method, args.task, args.policies)  # fails early on a missing or wrong artifact
    runner = EpisodeRunner(args.task, seed=args.seed, eval_starts=True, workers=worker_count(args))
    t0 = time.perf_counter()
    # The training episodes' own worker pool (spawned: a child forked from a process that has
    # run torch can deadlock in its first forward pass; the state network's check hung so).
    rows = [result.to_json() for result, _ in runner.run_batch([(i, policy) for i in range(args.trials)], _same)]
    s = summarize([TrialOutcome(r["success"], r["duration_s"], np.asarray(r["max_accel_m_s2"]), r["cause"])
                   for r in rows])  # fmt: skip
    figures = {
        "task": args.task, "method": args.method, "seed": args.seed, "trials": s.trials, "successes": s.successes,
        "success_rate": s.success_rate, "wilson95": list(s.wilson95),
        "duration_mean_s": s.duration_mean_s, "duration_std_s": s.duration_std_s,
        "success_duration_mean_s": s.success_duration_mean_s,
        "max_accel_mean": s.max_accel_mean.round(4).tolist(), "max_accel_std": s.max_accel_std.round(4).tolist(),
        "causes": {c: sum(1 for r in rows if r["cause"] == c) for c in sorted({r["cause"] for r in rows})},
        "wall_s": round(time.perf_counter() - t0, 1),
    }  # fmt: skip
    print(json.dumps({k: v for k, v in figures.items()}, indent=1))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({**figures, "rows": rows}, indent=1) + "\n")
    return 0


__all__ = ["TRAINERS", "TRAIN_METHODS", "add_train_parser"]
