"""Skill training: record (or reuse) demonstrations of a task with the scripted operator
(:mod:`pbhw.learning.demonstrator`), fit one DMP per skill by ridge regression
(:mod:`pbhw.learning.skill_fitting`), optionally refine each with REPS on its own reward
(:mod:`pbhw.learning.skill_refinement`), and write the :class:`pbhw.policy.skill_set.SkillSet`
as ``<out_dir>/<task>.pt`` + ``<task>.json``. With ``base`` (a skill set of another task) only the
final skill is trained and reach / adjust / contact are taken over unchanged (transfer, paper
Fig. 3).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pbhw.errors import ConfigError
from pbhw.policy.demonstration import Demonstration
from pbhw.policy.dmp import DMP
from pbhw.policy.skill_set import FREE_SPACE_SKILLS, SkillSet
from pbhw.provenance import git_commit, invocation
from pbhw.tasks import FINAL_SKILL, SKILL_CHAIN, task_skills

if TYPE_CHECKING:
    from pbhw.learning.recorded_demonstration import RecordedDemonstration
    from pbhw.learning.skill_refinement import RefineConfig

Progress = Callable[[str], None]


def train_skills(
    task: str,
    *,
    seed: int = 0,
    out_dir: str | Path | None = None,
    n_demos: int = 10,
    demos_dir: str | Path | None = None,
    base: SkillSet | None = None,
    refine_config: RefineConfig | None = None,
    refine: tuple[str, ...] | None = None,
    checkpoint_dir: str | Path | None = None,
    progress: bool = True,
    command: str | None = None,
    workers: int = 1,
) -> SkillSet:
    """Train the skill set of ``task`` (see the module docstring).

    Args:
        task: The task.
        seed: Demonstration i is recorded with rig seed ``seed + i``; REPS is seeded from it.
        out_dir: Where ``<task>.pt`` + ``.json`` go (None: not written).
        n_demos: Demonstrations to record (ignored when ``demos_dir`` holds them).
        demos_dir: Directory with ``demo_*.h5`` of this task to reuse, or where to record them
            (default ``<out_dir>/demonstrations/<task>``, or a temporary one).
        base: Transfer: reach / adjust / contact unchanged from this set; fit only the final skill.
        refine_config: REPS refinement of the trained skills (None: regression only;
            :data:`pbhw.learning.presets.TRANSFER_REFINE` holds the transferred tasks' defaults).
        refine: Which of the trained skills REPS refines (default all of them), in order.
        checkpoint_dir: REPS checkpoints (resume from them when present).
        progress: Progress bars on stderr.
        command: Recorded in the provenance (default the process's command line).
        workers: Processes the REPS episodes of a batch run in (the result does not depend on it).
    """
    import tempfile

    from pbhw.learning.skill_fitting import mean_durations

    task_skills(task)  # validates the task
    if n_demos < 1:
        raise ConfigError("train_skills.n_demos", f"must be >= 1, got {n_demos}")
    wall0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="pbhw-demos-") as tmp:
        default_root = Path(out_dir) / "demonstrations" if out_dir else Path(tmp)
        root = Path(demos_dir) if demos_dir is not None else default_root
        task_dir = root if root.name == task else root / task
        recorded = _demonstrations(task, task_dir, n_demos, seed, progress)
        trained = [FINAL_SKILL[task]] if base is not None else list(task_skills(task))
        dmps, metrics, demos_by_skill = _fit_skills(recorded, trained)
        durations = mean_durations(recorded)
        n_used = len(recorded)
    if base is not None:
        # Transfer (paper Fig. 3): the chain as trained on the base task, unchanged.
        for name in SKILL_CHAIN:
            dmps[name] = base.dmps[name].copy()
            durations[name] = base.durations_s[name]
    skills = SkillSet(task, dmps, {k: durations[k] for k in task_skills(task)})
    if refine_config is not None:
        names = list(trained if refine is None else refine)
        bad = [n for n in names if n not in trained]
        if bad:
            raise ConfigError("train_skills.refine", f"{bad} are not trained here; trained: {trained}")
        metrics["reps"] = _refine(skills, names, demos_by_skill, refine_config, seed, workers, checkpoint_dir, progress)
    skills.provenance = {
        "command": command or invocation(),
        "seed": seed,
        "commit": git_commit(),
        "demonstrations": n_used,
        "trained_skills": trained,
        "transferred_from": None if base is None else base.task,
        "durations_s": skills.durations_s,
        "metrics": metrics,
        "wall_s": time.perf_counter() - wall0,
    }
    if out_dir is not None:
        skills.save(Path(out_dir) / f"{task}.pt")
    return skills


def _demonstrations(
    task: str, task_dir: Path, n_demos: int, seed: int, progress: bool
) -> list[RecordedDemonstration]:
    """The successful demonstrations in ``task_dir``, ``n_demos`` recorded there first (rig
    seeds ``seed + i``) when it holds none."""
    from pbhw.learning.demonstrator import record_demonstrations
    from pbhw.learning.recorded_demonstration import load_demonstrations

    if not sorted(task_dir.glob("demo_*.h5")):
        results = record_demonstrations(task, n=n_demos, seed=seed, out_dir=task_dir.parent)
        if progress:
            ok = sum(r.success for r in results)
            print(f"[pbhw train skills] {task}: {ok}/{len(results)} demonstrations succeeded", file=sys.stderr)
    recorded = load_demonstrations(task_dir)
    if not recorded:
        raise ConfigError("train_skills.demos", f"no successful demonstrations of {task} in {task_dir}")
    return recorded


def _fit_skills(
    recorded: list[RecordedDemonstration], trained: list[str]
) -> tuple[dict[str, DMP], dict[str, Any], dict[str, list[Demonstration]]]:
    """One DMP per skill of ``trained`` fitted on its segments of ``recorded``; the fit's
    metrics (each skill's relative reproduction RMSE, and for the free-space skills the fit on
    each demonstration alone; mean and max); the skills' demonstrations."""
    from pbhw.learning.skill_fitting import (
        fit_skill,
        per_demonstration_rmse,
        reproduction_rmse,
        skill_demonstrations,
    )

    dmps: dict[str, DMP] = {}
    metrics: dict[str, Any] = {"reproduction_rel_rmse": {}, "per_demo_fit_rel_rmse": {}}
    demos_by_skill = {}
    for name in trained:
        demos_by_skill[name] = demos = skill_demonstrations(recorded, name)
        dmps[name] = fit_skill(name, demos)
        rel = [reproduction_rmse(dmps[name], d)[1] for d in demos]
        metrics["reproduction_rel_rmse"][name] = {"mean": float(np.mean(rel)), "max": float(np.max(rel))}
        if name in FREE_SPACE_SKILLS:
            one = per_demonstration_rmse(name, demos)
            metrics["per_demo_fit_rel_rmse"][name] = {"mean": float(np.mean(one)), "max": float(np.max(one))}
    return dmps, metrics, demos_by_skill


def _refine(
    skills: SkillSet,
    names: list[str],
    demos_by_skill: dict[str, list[Demonstration]],
    refine_config: RefineConfig,
    seed: int,
    workers: int,
    checkpoint_dir: str | Path | None,
    progress: bool,
) -> dict[str, Any]:
    """REPS refinement of ``names`` in order (:func:`pbhw.learning.skill_refinement.refine_skills`),
    with progress bars on stderr if ``progress``; its metrics."""
    from pbhw.learning.skill_refinement import refine_skills
    from pbhw.learning.training_episode import episode_progress

    task = skills.task
    return refine_skills(
        skills, names, demos=demos_by_skill, cfg=refine_config, seed=seed, workers=workers,
        checkpoint_dir=checkpoint_dir, progress=(lambda name: episode_progress(f"[refine {task}/{name}]"))
        if progress else None,
    )  # fmt: skip
