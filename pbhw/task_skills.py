"""A task's skill set: the fitted (and optionally REPS-refined) DMP of each of its skills, the
stable hand-over between skill training and everything that uses the skills.

Consumers (the baselines in :mod:`pbhw.baselines`, the blending strategies, ``pbhw train``)
need only this API:

* :func:`train_skills` ``(task, *, seed, out_dir, ...) -> SkillSet``: record (or reuse)
  demonstrations of the task with the scripted operator (:mod:`pbhw.demonstrator`), fit one DMP
  per skill by ridge regression (:mod:`pbhw.skill_sequence`), optionally refine each with REPS on
  its own reward (:mod:`pbhw.skill_refinement`), and write ``<out_dir>/<task>.pt`` +
  ``<task>.json``. With ``base`` (a skill set of another task) only the final skill is trained
  and reach / adjust / contact are taken over unchanged (transfer, paper Fig. 3).
* :func:`load_skills` ``(path) -> SkillSet`` (``torch.load(weights_only=True)``) and
  :func:`load_shipped_skills` ``(task)`` for the skill sets shipped in
  ``pbhw/policies/skills/<task>.pt``.
* :meth:`SkillSet.primitives` ``(mask)`` -> fresh :class:`pbhw.blending.DMPPrimitive` per skill in
  the task's order (reach, adjust, contact, final), ready for :class:`pbhw.blending.BlendedPolicy`;
  :meth:`SkillSet.fresh_dmps` the bare DMPs (independent copies: every trial gets its own state).

A :class:`SkillSet` holds, per skill: the DMP (weights, goals b_g / f_g / p_g, target priors),
and the mean demonstrated duration [s] (baseline 1's fixed durations, baseline 2's initial
trigger times). The ``.pt`` file is a plain dict of numbers, strings and float64 tensors; the
``.json`` beside it is the provenance: command, seed, commit, demonstrations used, metrics
(reproduction RMSE per skill, REPS returns), wall time.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from pbhw.blending import DMPPrimitive
from pbhw.blending_state import AblationMask
from pbhw.demonstrator import FINAL_SKILL, SKILL_CHAIN, task_skills
from pbhw.dmp import DMP
from pbhw.errors import ConfigError
from pbhw.provenance import git_commit, invocation

if TYPE_CHECKING:
    from pbhw.skill_refinement import RefineConfig

SKILLSET_FORMAT = "pbhw.skillset/1"
FREE_SPACE_SKILLS = ("reach", "adjust")
"""Skills whose open-loop reproduction is a meaningful check (in contact the motion is the
part's, the DMP's target is the push)."""
"""Format tag of a skill-set file."""


class SkillSetError(ConfigError):
    """A skill-set file is missing, malformed or made for another task."""


@dataclass
class SkillSet:
    """The DMP of each skill of ``task`` with its mean demonstrated duration.

    Attributes:
        task: ``open_cap``, ``turn_dial`` or ``turn_breaker``.
        dmps: DMP per skill name (reach, adjust, contact, the task's final skill).
        durations_s: Mean demonstrated duration per skill [s].
        provenance: What made it (command, seed, commit, metrics); JSON-able.
    """

    task: str
    dmps: dict[str, DMP]
    durations_s: dict[str, float]
    provenance: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        order = task_skills(self.task)
        for name in order:
            if name not in self.dmps:
                raise SkillSetError(f"skillset.{self.task}.dmps", f"no DMP for skill {name!r}; need {list(order)}")
            if name not in self.durations_s or not self.durations_s[name] > 0:
                raise SkillSetError(f"skillset.{self.task}.durations_s", f"need a duration > 0 for {name!r}")
            if self.dmps[name].skill.name != name:
                raise SkillSetError(f"skillset.{self.task}.dmps.{name}", f"holds a {self.dmps[name].skill.name} DMP")

    @property
    def skills(self) -> tuple[str, ...]:
        """The task's skills in order: reach, adjust, contact, final skill."""
        return task_skills(self.task)

    @property
    def final_skill(self) -> str:
        return FINAL_SKILL[self.task]

    def fresh_dmps(self) -> dict[str, DMP]:
        """Independent copies of the DMPs (their integration state is per trial)."""
        return {name: self.dmps[name].copy() for name in self.skills}

    def primitives(self, mask: AblationMask | None = None) -> list[DMPPrimitive]:
        """One blendable primitive per skill, in the task's order, on fresh DMP copies; their
        features are read from the blending state under ``mask``."""
        fresh = self.fresh_dmps()
        return [DMPPrimitive(fresh[name], mask) for name in self.skills]

    def with_final_from(self, other: SkillSet) -> SkillSet:
        """This set's reach / adjust / contact with ``other``'s task and final skill (transfer)."""
        dmps = {s: self.dmps[s].copy() for s in SKILL_CHAIN} | {other.final_skill: other.dmps[other.final_skill].copy()}
        durations = {s: self.durations_s[s] for s in SKILL_CHAIN} | {
            other.final_skill: other.durations_s[other.final_skill]
        }
        return SkillSet(other.task, dmps, durations, dict(other.provenance))

    # --- persistence ------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Plain dict (numbers, strings, tensors) for ``torch.save`` / ``weights_only`` loading."""
        return {
            "format": SKILLSET_FORMAT,
            "task": self.task,
            "skills": list(self.skills),
            "dmps": {name: self.dmps[name].state_dict() for name in self.skills},
            "durations_s": {name: float(self.durations_s[name]) for name in self.skills},
        }

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Any], where: str = "skillset") -> SkillSet:
        if not isinstance(state, Mapping) or state.get("format") != SKILLSET_FORMAT:
            fmt = state.get("format") if isinstance(state, Mapping) else type(state).__name__
            raise SkillSetError(f"{where}.format", f"expected {SKILLSET_FORMAT!r}, got {fmt!r}")
        task = str(state.get("task"))
        if task not in FINAL_SKILL:
            raise SkillSetError(f"{where}.task", f"unknown task {task!r}; valid: {sorted(FINAL_SKILL)}")
        dmps = {name: DMP.from_state_dict(d, f"{where}.dmps.{name}") for name, d in dict(state.get("dmps", {})).items()}
        durations = {name: float(v) for name, v in dict(state.get("durations_s", {})).items()}
        return cls(task, dmps, durations)

    def save(self, path: str | Path) -> Path:
        """Write ``path`` (.pt) and its provenance ``path`` with suffix .json; returns the .pt path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".pt.tmp")
        torch.save(self.state_dict(), tmp)
        tmp.replace(path)
        meta = {"format": SKILLSET_FORMAT, "task": self.task, "skills": list(self.skills), **self.provenance}
        path.with_suffix(".json").write_text(json.dumps(meta, indent=2, default=_json_default) + "\n")
        return path


def _json_default(o: object) -> object:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON-able: {type(o).__name__}")


def load_skills(path: str | Path, task: str | None = None) -> SkillSet:
    """Read a skill set written by :meth:`SkillSet.save` (``torch.load(weights_only=True)``);
    its provenance JSON is attached when present. With ``task``, a set for another task raises
    :class:`SkillSetError`."""
    path = Path(path)
    if not path.is_file():
        raise SkillSetError("skillset.path", f"{path} not found; create it with `pbhw train skills --task <task>`")
    try:
        state = torch.load(path, weights_only=True)
    except Exception as exc:  # torch raises several unrelated types for a bad file
        raise SkillSetError("skillset.path", f"{path}: not a readable skill-set file ({exc})") from exc
    out = SkillSet.from_state_dict(state, str(path))
    meta = path.with_suffix(".json")
    if meta.is_file():
        out.provenance = json.loads(meta.read_text())
    if task is not None and out.task != task:
        raise SkillSetError("skillset.task", f"{path} holds the skills of task {out.task!r}, not {task!r}")
    return out


def shipped_skills_dir() -> Path:
    """Where the shipped skill sets live (``pbhw/policies/skills``)."""
    return Path(str(resources.files("pbhw") / "policies" / "skills"))


def load_shipped_skills(task: str, directory: str | Path | None = None) -> SkillSet:
    """The skill set of ``task`` in ``directory`` (default the shipped ones), checked for the task."""
    return load_skills(Path(directory or shipped_skills_dir()) / f"{task}.pt", task)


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
            :data:`pbhw.skill_refinement.TRANSFER_REFINE` holds the transferred tasks' defaults).
        refine: Which of the trained skills REPS refines (default all of them), in order.
        checkpoint_dir: REPS checkpoints (resume from them when present).
        progress: Progress bars on stderr.
        command: Recorded in the provenance (default the process's command line).
        workers: Processes the REPS episodes of a batch run in (the result does not depend on it).
    """
    import tempfile

    from pbhw.demonstrator import load_demonstrations, record_demonstrations
    from pbhw.skill_sequence import (
        fit_skill,
        mean_durations,
        per_demonstration_rmse,
        reproduction_rmse,
        skill_demonstrations,
    )

    task_skills(task)  # validates the task
    if n_demos < 1:
        raise ConfigError("train_skills.n_demos", f"must be >= 1, got {n_demos}")
    wall0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="pbhw-demos-") as tmp:
        default_root = Path(out_dir) / "demonstrations" if out_dir else Path(tmp)
        root = Path(demos_dir) if demos_dir is not None else default_root
        task_dir = root if root.name == task else root / task
        if not sorted(task_dir.glob("demo_*.h5")):
            results = record_demonstrations(task, n=n_demos, seed=seed, out_dir=task_dir.parent)
            if progress:
                ok = sum(r.success for r in results)
                print(f"[pbhw train skills] {task}: {ok}/{len(results)} demonstrations succeeded", file=sys.stderr)
        recorded = load_demonstrations(task_dir)
        if not recorded:
            raise ConfigError("train_skills.demos", f"no successful demonstrations of {task} in {task_dir}")
        trained = [FINAL_SKILL[task]] if base is not None else list(task_skills(task))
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
        durations = mean_durations(recorded)
        n_used = len(recorded)
    if base is not None:
        # Transfer (paper Fig. 3): the chain as trained on the base task, unchanged.
        for name in SKILL_CHAIN:
            dmps[name] = base.dmps[name].copy()
            durations[name] = base.durations_s[name]
    skills = SkillSet(task, dmps, {k: durations[k] for k in task_skills(task)})
    if refine_config is not None:
        from pbhw.skill_refinement import refine_skills
        from pbhw.train_skills_cli import episode_progress

        names = list(trained if refine is None else refine)
        bad = [n for n in names if n not in trained]
        if bad:
            raise ConfigError("train_skills.refine", f"{bad} are not trained here; trained: {trained}")
        metrics["reps"] = refine_skills(
            skills, names, demos=demos_by_skill, cfg=refine_config, seed=seed, workers=workers,
            checkpoint_dir=checkpoint_dir, progress=(lambda name: episode_progress(f"[refine {task}/{name}]"))
            if progress else None,
        )  # fmt: skip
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
