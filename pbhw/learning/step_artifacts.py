"""The artifacts of ``pbhw train``'s single steps: a task's skill set, baseline 1 and baseline 2.

* :func:`train_skill_set` records (or reuses) demonstrations and fits the task's skill set into
  ``<skills_dir>/<task>.pt`` + ``.json``. For ``turn_dial`` and ``turn_breaker`` it transfers by
  default (paper Fig. 3): reach / adjust / contact come unchanged from the open_cap skill set and
  only the final skill is fitted (to that task's demonstrations), then refined by REPS on its own
  reward (:func:`refine_config`; checkpoints in ``out/train/skills/<task>``, resumed).
* :func:`train_baseline1_artifact`: baseline 1, the skill set at its demonstrated durations.
* :func:`train_baseline2_artifact`: baseline 2's trigger times learned with REPS through the
  evaluation's trial protocol, its training curve beside the artifact.

Skill sets are read from the folder given and, where it has none, from the shipped
``pbhw/policies/skills``; artifacts are written only where told (default under ``out/``). Every
artifact's JSON carries the command, seed, commit, the skill set's provenance and the final
metrics; every step prints progress on stderr.
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from pbhw.learning.train_options import DEFAULT_OUT, DEFAULT_WORK, DEMOS_DIR
from pbhw.tasks import SOURCE_TASK

if TYPE_CHECKING:
    from pbhw.learning.skill_refinement import RefineConfig
    from pbhw.policy.skill_set import SkillSet

DEFAULT_SKILLS_DIR = DEFAULT_OUT / "skills"


def load_input_skills(task: str, skills_dir: str | Path) -> SkillSet:
    """``task``'s skill set from ``skills_dir``, else the shipped one (checked for the task)."""
    from pbhw.policy.skill_set import load_shipped_skills, shipped_skills_dir

    own = Path(skills_dir) / f"{task}.pt"
    return load_shipped_skills(task, skills_dir if own.is_file() else shipped_skills_dir())


def train_skill_set(
    task: str,
    *,
    seed: int = 0,
    demos_dir: str | Path = DEMOS_DIR,
    n_demos: int = 10,
    from_task: str | None = "auto",
    skills_dir: str | Path = DEFAULT_SKILLS_DIR,
    reps_iterations: int | None = None,
    reps_samples: int | None = None,
    reps_rel_std: float | None = None,
    reps_abs_std: float | None = None,
    refine: tuple[str, ...] | None = None,
    train_dir: str | Path = DEFAULT_WORK,
    workers: int = 1,
) -> Path:
    """Fit and write the skill set of ``task`` into ``skills_dir``; returns its .pt path.
    ``from_task="auto"`` transfers from open_cap for the other tasks (its set from ``skills_dir``,
    else the shipped one); None fits every skill. The REPS refinement (:func:`refine_config`) is
    the task's default unless given; its episodes run ``workers`` at a time."""
    from pbhw.learning.skill_training import train_skills

    out = Path(skills_dir)
    src = (SOURCE_TASK if task != SOURCE_TASK else None) if from_task == "auto" else from_task
    base = load_input_skills(src, out) if src else None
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
    that task's :data:`pbhw.learning.presets.TRANSFER_REFINE` entry (its reward sensor is all
    that the transferred chain has to adapt to); open_cap's skills are not. Given values
    override the default; ``iterations=0`` turns the refinement off."""
    from pbhw.learning.presets import TRANSFER_REFINE
    from pbhw.learning.skill_refinement import RefineConfig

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
    task: str, *, seed: int = 0, skills_dir: str | Path = DEFAULT_SKILLS_DIR, policies_dir: str | Path = DEFAULT_OUT
) -> Path:
    """Baseline 1 from the task's skill set, written into ``policies_dir``; returns its path."""
    from pbhw.learning.baseline2 import provenance
    from pbhw.policy.skill_sequence_policy import baseline1, save_baseline

    skills = load_input_skills(task, skills_dir)
    policy = baseline1(skills)
    prov = provenance(seed=seed, skills=skills.provenance, metrics={"switch_s": policy.switch_s})
    path = save_baseline(policy, policies_dir, prov)
    print(f"[pbhw train baseline1] {task}: wrote {path} (durations {policy.switch_s})", file=sys.stderr)
    return path


def train_baseline2_artifact(
    task: str,
    *,
    seed: int = 0,
    iterations: int = 6,
    samples: int = 6,
    resume: bool = False,
    skills_dir: str | Path = DEFAULT_SKILLS_DIR,
    policies_dir: str | Path = DEFAULT_OUT,
    train_dir: str | Path = DEFAULT_WORK,
    workers: int = 1,
) -> Path:
    """Baseline 2: REPS on the trigger times (a batch's episodes ``workers`` at a time);
    writes the artifact and its curve into ``policies_dir``, the checkpoint under ``train_dir``."""
    from pbhw.learning.baseline2 import Baseline2Config, provenance, train_baseline2
    from pbhw.learning.training_episode import EpisodeRunner, episode_progress
    from pbhw.policy.skill_sequence_policy import save_baseline

    skills = load_input_skills(task, skills_dir)
    work = Path(train_dir) / "baseline2" / task
    cfg = Baseline2Config(iterations=iterations, samples=samples)
    runner = EpisodeRunner(task, seed=seed, workers=workers)
    trained = train_baseline2(
        skills, runner, cfg, seed=seed, checkpoint=work / "checkpoint.json", resume=resume,
        progress=episode_progress(f"[pbhw train baseline2] {task}"),
    )  # fmt: skip
    pdir = Path(policies_dir)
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


__all__ = ["refine_config", "train_baseline1_artifact", "train_baseline2_artifact", "train_skill_set"]
