"""``pbhw train``: the training pipeline, per skill set, per method, per task.

Skills first (on turn_dial / turn_breaker only the final one; reach, adjust, contact and the blend
strategies transferred from open_cap), then the method, a check, the artifact <out>/<method>/<task>.pt +
.json and its curve; or one STEP alone. Inputs missing from --out are read from the shipped
pbhw/policies, written only when --out names it. How they were trained: docs/experiments.md.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from pbhw.errors import ConfigError
from pbhw.learning import pipeline
from pbhw.learning.pipeline import TRAIN_METHODS, expand
from pbhw.learning.train_options import DEFAULT_OUT, DEFAULT_WORK, TEACHERS, TrainOptions
from pbhw.tasks import SOURCE_TASK, TASKS


def train_options(args: argparse.Namespace) -> TrainOptions:
    """The :class:`TrainOptions` of ``pbhw train``'s arguments (checked there)."""
    return TrainOptions(
        out=Path(args.out), work=Path(args.work), seed=args.seed, episodes=args.episodes, batch=args.batch,
        check_trials=args.check_trials, time_limit_s=args.time_limit, mask=args.mask, teacher=args.teacher,
        resume=args.resume, workers=args.workers, quiet=args.quiet,
    )  # fmt: skip


def _cmd_train(args: argparse.Namespace) -> int:
    """Run ``pbhw train`` (the module docstring is its ``--help``): skills, then the method, a
    short check and the artifact, each step reusing what an earlier one left in ``--out``. The
    steps in full: docs/training.md."""
    options = train_options(args)
    tasks = expand(args.task, TASKS, "task")
    if args.method is None:
        raise ConfigError("train.method", f"give --method ({'|'.join(TRAIN_METHODS)}|all), or a STEP (skills, ...)")
    methods = expand(args.method, TRAIN_METHODS, "method")
    import torch

    from pbhw.learning.training_episode import use_ray

    torch.set_num_threads(max(1, args.threads))
    use_ray(args.ray)
    pipeline.train(tasks, methods, options)
    return 0


def add_train_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``pbhw train`` on the CLI's sub-parsers."""
    train = subparsers.add_parser(
        "train",
        help="train skills, blending strategies, baselines (per task, per method); write the policy artifacts",
        description=__doc__.split("\n\n", 1)[1] if __doc__ else None,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    train.add_argument(
        "--task", default=SOURCE_TASK, metavar="T", help=f"{'|'.join(TASKS)}|all (default {SOURCE_TASK})"
    )
    train.add_argument("--method", default=None, metavar="M", help=f"{'|'.join(TRAIN_METHODS)}|all")
    train.add_argument(
        "--seed", type=int, default=0, metavar="N", help="seed of demonstrations, starts, learners (default 0)"
    )
    train.add_argument("--episodes", type=int, default=None, metavar="N",
                       help="training episodes (default: the method's; REPS: whole batches)")  # fmt: skip
    train.add_argument("--batch", type=int, default=8, metavar="N", help="episodes per REPS update (default 8)")
    train.add_argument("--check-trials", type=int, default=10, metavar="N",
                       help="check episodes, held-out training starts (default 10)")  # fmt: skip
    train.add_argument(
        "--time-limit", type=float, default=10.0, metavar="S", help="policy time limit per episode [s] (default 10)"
    )
    train.add_argument("--ablation", dest="mask", default=None, metavar="MASK",
                       help="blend-state: the s_t entries it sees, as in pbhw eval (default all)")  # fmt: skip
    train.add_argument("--teacher", default=None, choices=TEACHERS,
                       help="blend-state: imitate the hand-over rule (default) or the demo schedule")  # fmt: skip
    train.add_argument("--out", default=str(DEFAULT_OUT), metavar="DIR",
                       help=f"skills and artifacts written here (default {DEFAULT_OUT})")  # fmt: skip
    train.add_argument("--work", default=str(DEFAULT_WORK), metavar="DIR",
                       help=f"checkpoints (default {DEFAULT_WORK})")  # fmt: skip
    train.add_argument("--resume", action="store_true", help="continue from the checkpoints in --work")
    train.add_argument("--workers", type=int, default=None, metavar="N",
                       help="episode processes (default one per CPU; same artifacts for any N)")  # fmt: skip
    train.add_argument("--ray", default=None, metavar="ADDRESS",
                       help="run the episodes on this Ray cluster (HOST:PORT) instead; same artifacts")  # fmt: skip
    train.add_argument("--threads", type=int, default=1, metavar="N", help="torch CPU threads (default 1)")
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


def _cmd_check(args: argparse.Namespace) -> int:
    import json

    from pbhw.evaluation.metrics import TrialOutcome, summarize
    from pbhw.learning.train_options import resolve_workers
    from pbhw.learning.training_episode import EpisodeRunner
    from pbhw.policy.interface import load_policy

    if args.trials < 1:
        raise ConfigError("train.check.trials", f"must be >= 1, got {args.trials}")
    policy = load_policy(args.method, args.task, args.policies)  # fails early on a missing or wrong artifact
    runner = EpisodeRunner(args.task, seed=args.seed, eval_starts=True, workers=resolve_workers(args.workers))
    t0 = time.perf_counter()
    # The training episodes' own worker pool (spawned: a child forked from a process that has
    # run torch can deadlock in its first forward pass; the state network's check hung so).
    rows = [result.to_json() for result, _ in runner.run_batch([(i, policy) for i in range(args.trials)], _as_is)]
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


def _as_is(policy: Any) -> Any:
    return policy


__all__ = ["add_train_parser", "train_options"]
