"""Training entry points for the skills and the two baselines, as functions and as
sub-commands for ``pbhw train``.

``pbhw train`` is assembled in :mod:`pbhw.cli.main`; this module contributes its sub-commands with
:func:`add_parsers` (``subparsers`` is the ``train`` parser's sub-parser action; each parser
sets ``func(args) -> int``)::

    pbhw train skills    --task T [--seed S] [--demos DIR] [--from-task open_cap]
                         [--reps-iterations N --reps-samples M --refine adjust,open_cap]
    pbhw train baseline1 --task T [--seed S]
    pbhw train baseline2 --task T [--seed S] [--iterations N] [--samples N] [--resume]

It also runs on its own: ``python -m pbhw.cli.train_skills skills --task open_cap``.

* :func:`train_skill_set` records (or reuses) demonstrations and fits the task's skill set into
  ``pbhw/policies/skills/<task>.pt`` + ``.json``. For ``turn_dial`` and ``turn_breaker`` it
  transfers by default (paper Fig. 3): reach / adjust / contact come unchanged from the
  open_cap skill set and only the final skill is fitted (to that task's demonstrations). With
  ``--reps-iterations`` each trained skill is then refined by REPS on its own reward
  (:mod:`pbhw.learning.skill_refinement`; checkpoints in ``out/train/skills/<task>``, resumed).
* :func:`train_baseline1_artifact` writes baseline 1 (the skill set at its demonstrated
  durations) to ``pbhw/policies/baseline1/<task>.pt``.
* :func:`train_baseline2_artifact` learns baseline 2's trigger times with REPS (training
  episodes through the evaluation's trial protocol, :class:`pbhw.learning.training_episode.EpisodeRunner`)
  and writes ``pbhw/policies/baseline2/<task>.pt``, its training curve beside it
  (``<task>.curve.csv/.json/.png``: success rate against episodes) and its checkpoint under
  ``out/train/baseline2/<task>``.

Every artifact's JSON carries the command, seed, commit, the skill set's provenance and the
final metrics; every step prints progress on stderr.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pbhw.policy.interface import default_policies_dir

if TYPE_CHECKING:
    from pbhw.learning.skill_refinement import RefineConfig

DEFAULT_DEMOS_DIR = Path("out/demonstrations")
DEFAULT_TRAIN_DIR = Path("out/train")
TRANSFER_SOURCE = "open_cap"
"""The task whose reach / adjust / contact the other tasks reuse (paper Fig. 3)."""


def train_skill_set(
    task: str,
    *,
    seed: int = 0,
    demos_dir: str | Path = DEFAULT_DEMOS_DIR,
    n_demos: int = 10,
    from_task: str | None = "auto",
    skills_dir: str | Path | None = None,
    reps_iterations: int | None = None,
    reps_samples: int | None = None,
    reps_rel_std: float | None = None,
    reps_abs_std: float | None = None,
    refine: tuple[str, ...] | None = None,
    train_dir: str | Path = DEFAULT_TRAIN_DIR,
    workers: int = 1,
) -> Path:
    """Fit and write the skill set of ``task``; returns its .pt path. ``from_task="auto"``
    transfers from open_cap for the other tasks; None fits every skill. The REPS refinement
    (:func:`refine_config`) is the task's default unless given; its episodes run ``workers``
    at a time."""
    from pbhw.learning.skill_training import train_skills
    from pbhw.policy.skill_set import load_shipped_skills, shipped_skills_dir

    out = Path(skills_dir or shipped_skills_dir())
    src = (TRANSFER_SOURCE if task != TRANSFER_SOURCE else None) if from_task == "auto" else from_task
    base = load_shipped_skills(src, out) if src else None
    cfg = refine_config(task, base is not None, reps_iterations, reps_samples, reps_rel_std, reps_abs_std)
    skills = train_skills(
        task, seed=seed, out_dir=out, n_demos=n_demos, demos_dir=demos_dir, base=base,
        refine_config=cfg, refine=refine, checkpoint_dir=Path(train_dir) / "skills" / task, workers=workers,
    )  # fmt: skip
    m = skills.provenance["metrics"]["reproduction_rel_rmse"]
    print(f"[pbhw train skills] {task}: wrote {out / (task + '.pt')}; reproduction RMSE/amplitude {m}", file=sys.stderr)
    return out / f"{task}.pt"


def refine_config(
    task: str,
    transferred: bool,
    iterations: int | None = None,
    samples: int | None = None,
    rel_std: float | None = None,
    abs_std: float | None = None,
) -> RefineConfig | None:
    """The REPS refinement of a skill-set training (a :class:`pbhw.learning.skill_refinement.RefineConfig`,
    or None for regression only). Default: a transferred task's final skill is refined with
    that task's :data:`pbhw.learning.skill_refinement.TRANSFER_REFINE` entry (its reward sensor is all
    that the transferred chain has to adapt to); open_cap's skills are not. Given values
    override the default; ``iterations=0`` turns the refinement off."""
    from dataclasses import replace

    from pbhw.learning.skill_refinement import TRANSFER_REFINE, RefineConfig

    base = TRANSFER_REFINE.get(task) if transferred else None
    if iterations == 0 or (base is None and iterations is None):
        return None
    cfg = base or RefineConfig()
    return replace(
        cfg,
        iterations=cfg.iterations if iterations is None else iterations,
        samples=cfg.samples if samples is None else samples,
        rel_std=cfg.rel_std if rel_std is None else rel_std,
        abs_std=cfg.abs_std if abs_std is None else abs_std,
    )


def train_baseline1_artifact(
    task: str, *, seed: int = 0, skills_dir: str | Path | None = None, policies_dir: str | Path | None = None
) -> Path:
    """Baseline 1 from the task's skill set; returns the artifact path."""
    from pbhw.learning.baseline2 import provenance
    from pbhw.policy.skill_sequence_policy import baseline1, save_baseline
    from pbhw.policy.skill_set import load_shipped_skills

    skills = load_shipped_skills(task, skills_dir)
    policy = baseline1(skills)
    prov = provenance(seed=seed, skills=skills.provenance, metrics={"switch_s": policy.switch_s})
    path = save_baseline(policy, policies_dir or default_policies_dir(), prov)
    print(f"[pbhw train baseline1] {task}: wrote {path} (durations {policy.switch_s})", file=sys.stderr)
    return path


def train_baseline2_artifact(
    task: str,
    *,
    seed: int = 0,
    iterations: int = 6,
    samples: int = 6,
    resume: bool = False,
    skills_dir: str | Path | None = None,
    policies_dir: str | Path | None = None,
    train_dir: str | Path = DEFAULT_TRAIN_DIR,
    workers: int = 1,
) -> Path:
    """Baseline 2: REPS on the trigger times (a batch's episodes ``workers`` at a time);
    writes the artifact, curve and checkpoint."""
    from pbhw.learning.baseline2 import Baseline2Config, provenance, train_baseline2
    from pbhw.learning.training_episode import EpisodeRunner, episode_progress
    from pbhw.policy.skill_sequence_policy import save_baseline
    from pbhw.policy.skill_set import load_shipped_skills

    skills = load_shipped_skills(task, skills_dir)
    work = Path(train_dir) / "baseline2" / task
    cfg = Baseline2Config(iterations=iterations, samples=samples)
    runner = EpisodeRunner(task, seed=seed, workers=workers)
    trained = train_baseline2(
        skills, runner, cfg, seed=seed, checkpoint=work / "checkpoint.json", resume=resume,
        progress=episode_progress(f"[pbhw train baseline2] {task}"),
    )  # fmt: skip
    pdir = Path(policies_dir or default_policies_dir())
    curve_files = trained.curve.save(pdir / "baseline2" / f"{task}.curve")  # shipped beside the artifact
    last = trained.curve.rows[-cfg.samples :]
    metrics = {
        "switch_s": trained.policy.switch_s,
        "episodes": trained.episodes,
        "last_iteration_success_rate": sum(r["success"] for r in last) / max(len(last), 1),
        "last_iteration_mean_return": sum(r["return"] for r in last) / max(len(last), 1),
        **trained.stats,
    }
    prov = provenance(
        seed=seed, config=cfg.__dict__, skills=skills.provenance, metrics=metrics, train_wall_s=trained.wall_s,
        curve=[str(p) for p in curve_files],
    )  # fmt: skip
    path = save_baseline(trained.policy, pdir, prov)
    print(f"[pbhw train baseline2] {task}: wrote {path} (trigger durations {trained.policy.switch_s})", file=sys.stderr)
    return path


# --------------------------------------------------------------------------------- CLI


def _tasks(value: str) -> list[str]:
    from pbhw.tasks import TASKS

    if value == "all":
        return list(TASKS)
    if value not in TASKS:
        raise argparse.ArgumentTypeError(f"unknown task {value!r}; valid: {list(TASKS)} or all")
    return [value]


def worker_count(args: argparse.Namespace) -> int:
    """``--workers``, else one per CPU this process may run on."""
    from pbhw.errors import ConfigError
    from pbhw.evaluation.runner import default_workers

    given = getattr(args, "workers", None)
    if given is None:
        return default_workers()
    if given < 1:
        raise ConfigError("train.workers", f"must be >= 1, got {given}")
    return int(given)


def _policies(args: argparse.Namespace) -> Path | None:
    """The step's artifact dir: its ``--policies``, else ``pbhw train --out``, else None (shipped)."""
    chosen = args.policies if args.policies is not None else getattr(args, "out", None)
    return None if chosen is None else Path(chosen)


def _skills_dir(args: argparse.Namespace) -> Path | None:
    p = _policies(args)
    return None if p is None else p / "skills"


def _run_skills(args: argparse.Namespace) -> int:
    for task in args.task:
        train_skill_set(
            task, seed=args.seed, demos_dir=args.demos, n_demos=args.demos_n, from_task=args.from_task,
            reps_iterations=args.reps_iterations, reps_samples=args.reps_samples, reps_rel_std=args.reps_rel_std,
            reps_abs_std=args.reps_abs_std, refine=tuple(args.refine.split(",")) if args.refine else None,
            skills_dir=_skills_dir(args), workers=worker_count(args),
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
            skills_dir=_skills_dir(args), policies_dir=_policies(args), workers=worker_count(args),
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
    sk = subparsers.add_parser("skills", parents=[common], help="fit the task's skill DMPs from demonstrations")
    sk.add_argument("--demos", type=Path, default=DEFAULT_DEMOS_DIR, help="demonstrations dir (recorded if empty)")
    sk.add_argument("--demos-n", type=int, default=10, help="demonstrations to record when none exist (default 10)")
    sk.add_argument("--from-task", default="auto", help="reuse reach/adjust/contact of this task (default: open_cap)")
    sk.add_argument(
        "--reps-iterations", type=int, default=None,
        help="REPS refinement iterations per trained skill (0: none; default: a transferred task's final skill "
        "is refined with its pbhw.learning.skill_refinement.TRANSFER_REFINE entry, open_cap's skills are not)",
    )  # fmt: skip
    sk.add_argument("--reps-samples", type=int, default=None, help="episodes per REPS iteration (default 8)")
    sk.add_argument("--reps-rel-std", type=float, default=None, help="REPS search std per weight, x |w|")
    sk.add_argument("--reps-abs-std", type=float, default=None, help="REPS search std floor per weight [m]")
    sk.add_argument("--policies", type=Path, default=None, help="artifact dir (default: shipped pbhw/policies)")
    sk.add_argument("--refine", default=None, help="comma-separated skills to refine (default: all trained ones)")
    sk.set_defaults(func=_run_skills)
    b1 = subparsers.add_parser("baseline1", parents=[common], help="baseline 1: skills for fixed durations")
    b1.add_argument("--policies", type=Path, default=None, help="artifact dir (default: shipped pbhw/policies)")
    b1.set_defaults(func=_run_baseline1)
    b2 = subparsers.add_parser("baseline2", parents=[common], help="baseline 2: trigger times learned with REPS")
    b2.add_argument("--policies", type=Path, default=None, help="artifact dir (default: shipped pbhw/policies)")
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
