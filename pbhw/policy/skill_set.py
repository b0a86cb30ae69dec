"""A task's skill set: the fitted (and optionally REPS-refined) DMP of each of its skills, the
stable hand-over between skill training and everything that uses the skills.

Consumers (the baselines in :mod:`pbhw.policy.skill_sequence_policy`, the blending strategies, ``pbhw train``)
need only this API:

* :func:`pbhw.learning.skill_training.train_skills` writes one (demonstrations, regression,
  optional REPS refinement; with a base set only the final skill is trained: paper Fig. 3).
* :func:`load_skills` ``(path) -> SkillSet`` (``torch.load(weights_only=True)``) and
  :func:`load_shipped_skills` ``(task)`` for the skill sets shipped in
  ``pbhw/policies/skills/<task>.pt``.
* :meth:`SkillSet.primitives` ``(mask)`` -> fresh :class:`pbhw.policy.blending.DMPPrimitive` per skill in
  the task's order (reach, adjust, contact, final), ready for :class:`pbhw.policy.blending.BlendedPolicy`;
  :meth:`SkillSet.fresh_dmps` the bare DMPs (independent copies: every trial gets its own state).

A :class:`SkillSet` holds, per skill: the DMP (weights, goals b_g / f_g / p_g, target priors),
and the mean demonstrated duration [s] (baseline 1's fixed durations, baseline 2's initial
trigger times). The ``.pt`` file is a plain dict of numbers, strings and float64 tensors; the
``.json`` beside it is the provenance: command, seed, commit, demonstrations used, metrics
(reproduction RMSE per skill, REPS returns), wall time.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from pbhw.errors import ConfigError
from pbhw.policy.blending import DMPPrimitive
from pbhw.policy.dmp import DMP
from pbhw.sensing.blending_state import AblationMask
from pbhw.tasks import FINAL_SKILL, SKILL_CHAIN, task_skills

if TYPE_CHECKING:
    pass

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
