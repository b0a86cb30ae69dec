"""``pbhw train``'s single steps as sub-commands: ``skills``, ``baseline1``, ``baseline2``.

``pbhw train`` is assembled in :mod:`pbhw.cli.train`; this module contributes these sub-commands
with :func:`add_parsers` (each parser sets ``func(args) -> int``)::

    pbhw train [--out DIR] skills    --task T [--seed S] [--demos DIR] [--from-task open_cap]
                                     [--reps-iterations N --reps-samples M --refine adjust,open_cap]
    pbhw train [--out DIR] baseline1 --task T [--seed S]
    pbhw train [--out DIR] baseline2 --task T [--seed S] [--iterations N] [--samples N] [--resume]

The steps read skill sets from the folder, else the shipped ones, and write only into the folder
(``--policies``, else ``pbhw train --out``, default ``out/policies``): what each writes,
:mod:`pbhw.learning.step_artifacts`. It also runs on its own:
``python -m pbhw.cli.train_skills skills --task open_cap``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from pbhw.learning.step_artifacts import train_baseline1_artifact, train_baseline2_artifact, train_skill_set
from pbhw.learning.train_options import DEFAULT_OUT, DEMOS_DIR, resolve_workers


def _tasks(value: str) -> list[str]:
    from pbhw.tasks import TASKS

    if value == "all":
        return list(TASKS)
    if value not in TASKS:
        raise argparse.ArgumentTypeError(f"unknown task {value!r}; valid: {list(TASKS)} or all")
    return [value]


def _policies(args: argparse.Namespace) -> Path:
    """The step's artifact dir: its ``--policies``, else ``pbhw train --out``, else out/policies."""
    chosen = args.policies if args.policies is not None else getattr(args, "out", None)
    return DEFAULT_OUT if chosen is None else Path(chosen)


def _skills_dir(args: argparse.Namespace) -> Path:
    return _policies(args) / "skills"


def _workers(args: argparse.Namespace) -> int:
    return resolve_workers(getattr(args, "workers", None))


def _run_skills(args: argparse.Namespace) -> int:
    for task in args.task:
        train_skill_set(
            task, seed=args.seed, demos_dir=args.demos, n_demos=args.demos_n, from_task=args.from_task,
            reps_iterations=args.reps_iterations, reps_samples=args.reps_samples, reps_rel_std=args.reps_rel_std,
            reps_abs_std=args.reps_abs_std, refine=tuple(args.refine.split(",")) if args.refine else None,
            skills_dir=_skills_dir(args), workers=_workers(args),
        )  # fmt: skip
    return 0


def _run_baseline1(args: argparse.Namespace) -> int:
    for task in args.task:
        train_baseline1_artifact(task, seed=args.seed, skills_dir=_skills_dir(args), policies_dir=_policies(args))
    return 0


def _run_baseline2(args: argparse.Namespace) -> int:
    for task in args.task:
        train_baseline2_artifact(
            task, seed=args.seed, iterations=args.iterations, samples=args.samples, resume=args.resume,
            skills_dir=_skills_dir(args), policies_dir=_policies(args), workers=_workers(args),
        )  # fmt: skip
    return 0


def add_parsers(subparsers: Any) -> None:
    """Add ``skills``, ``baseline1`` and ``baseline2`` to ``pbhw train``'s sub-parsers."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--task", type=_tasks, default=["open_cap"], help="open_cap, turn_dial, turn_breaker or all")
    common.add_argument("--seed", type=int, default=0, help="training seed (default 0)")
    common.add_argument("--workers", type=int, default=None, metavar="N",
                        help="processes a REPS batch's episodes run in (default: one per CPU; "
                        "the results do not depend on it)")  # fmt: skip
    common.add_argument("--policies", type=Path, default=None, metavar="DIR",
                        help=f"skill sets read here (else the shipped ones) and artifacts written here (default: "
                        f"pbhw train --out, {DEFAULT_OUT})")  # fmt: skip
    sk = subparsers.add_parser("skills", parents=[common], help="fit the task's skill DMPs from demonstrations")
    sk.add_argument("--demos", type=Path, default=DEMOS_DIR, help="demonstrations dir (recorded if empty)")
    sk.add_argument("--demos-n", type=int, default=10, help="demonstrations to record when none exist (default 10)")
    sk.add_argument("--from-task", default="auto", help="reuse reach/adjust/contact of this task (default: open_cap)")
    sk.add_argument(
        "--reps-iterations", type=int, default=None,
        help="REPS refinement iterations per trained skill (0: none; default: a transferred task's final skill "
        "is refined with its pbhw.learning.presets.TRANSFER_REFINE entry, open_cap's skills are not)",
    )  # fmt: skip
    sk.add_argument("--reps-samples", type=int, default=None, help="episodes per REPS iteration (default 8)")
    sk.add_argument("--reps-rel-std", type=float, default=None, help="REPS search std per weight, x |w|")
    sk.add_argument("--reps-abs-std", type=float, default=None, help="REPS search std floor per weight [m]")
    sk.add_argument("--refine", default=None, help="comma-separated skills to refine (default: all trained ones)")
    sk.set_defaults(func=_run_skills)
    b1 = subparsers.add_parser("baseline1", parents=[common], help="baseline 1: skills for fixed durations")
    b1.set_defaults(func=_run_baseline1)
    b2 = subparsers.add_parser("baseline2", parents=[common], help="baseline 2: trigger times learned with REPS")
    b2.add_argument("--iterations", type=int, default=6, help="REPS iterations (default 6)")
    b2.add_argument("--samples", type=int, default=6, help="episodes per iteration (default 6)")
    b2.add_argument("--resume", action="store_true", help="continue from out/train/baseline2/<task>/checkpoint.json")
    b2.set_defaults(func=_run_baseline2)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pbhw.cli.train_skills", description=__doc__.split("\n")[0])
    add_parsers(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
