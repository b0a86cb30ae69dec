"""The skill-sequence policies of the paper's baselines: the task's skills one after the other.

* **baseline 1**: reach → adjust → contact → final skill in that fixed order, each for a fixed
  duration (the mean demonstrated duration of the skill, :attr:`SkillSet.durations_s`);
* **baseline 2**: the same order, but each skill stops at a trigger time and the next starts;
  the trigger times are learned with REPS (:mod:`pbhw.learning.baseline2`).

Both are a :class:`SkillSequencePolicy` (satisfies :class:`pbhw.policy.interface.Policy`): at a
switch the next skill's DMP is reset with y_0 = the current end-effector position, its velocity
and phase x = 1; every policy step its phase advances by exp(−τ Δt) and its output ÿ (eq. 1) at
the measured position and velocity is the desired acceleration. The final skill runs until the
trial ends. Its "blending ratios" are the one-hot active skill (logged like a blend).

Artifacts: ``<policies>/<method>/<task>.pt`` (``torch.load(weights_only=True)``: the skill set
and the switch times) and ``<task>.json`` (``{"format": "pbhw-policy", "method", "task", ...}``
plus provenance: command, seed, commit, metrics). Importing this module registers the loaders of
both methods with :func:`pbhw.policy.interface.register_loader`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from pbhw.errors import ConfigError
from pbhw.policy.blend_policy import EndEffectorVelocity, read_policy_file, write_artifact
from pbhw.policy.dmp import DMP
from pbhw.policy.interface import (
    PolicyAction,
    PolicyArtifactError,
    PolicyContext,
    check_artifact_metadata,
    register_loader,
)
from pbhw.policy.skill_set import SkillSet
from pbhw.samples import RobotState
from pbhw.sensing.blending_state import BlendingState

BASELINE_FORMAT = "pbhw.baseline/1"
BASELINES = ("baseline1", "baseline2")


class SkillSequencePolicy:
    """Skills in the task's order, switching at fixed times (see the module docstring).

    Args:
        method: ``baseline1`` or ``baseline2``.
        skills: The task's skill set.
        switch_s: Duration [s] of each skill but the last (reach, adjust, contact); the last
            one runs until the trial ends.
    """

    def __init__(self, method: str, skills: SkillSet, switch_s: Mapping[str, float]) -> None:
        if method not in BASELINES:
            raise ConfigError("baseline.method", f"{method!r}; valid: {list(BASELINES)}")
        self.method = method
        self.skills = skills
        order = skills.skills
        for name in order[:-1]:
            if name not in switch_s or not float(switch_s[name]) > 0:
                raise ConfigError(f"{method}.switch_s.{name}", f"need a duration > 0 [s], got {switch_s.get(name)}")
        self.switch_s = {name: float(switch_s[name]) for name in order[:-1]}
        self._ends_s = np.cumsum([self.switch_s[n] for n in order[:-1]])
        self._dmps: dict[str, DMP] = {}
        self._vel = EndEffectorVelocity()
        self._t0: float | None = None
        self._active = -1
        self._last_t = 0.0

    @property
    def name(self) -> str:
        return self.method

    @property
    def primitives(self) -> tuple[str, ...]:
        return self.skills.skills

    def check_artifact(self, task: str) -> None:
        if task != self.skills.task:
            raise PolicyArtifactError(
                f"{self.method} policy was trained for task {self.skills.task!r}, not {task!r}; "
                f"use the {task} artifact (`pbhw train {self.method} --task {task}`)"
            )

    def reset(self, context: PolicyContext) -> None:
        self.check_artifact(context.task)
        self._dmps = self.skills.fresh_dmps()
        self._vel.reset()
        self._t0 = None
        self._active = -1

    @property
    def active_skill(self) -> str | None:
        """The skill running now (None before the first step)."""
        return self.skills.skills[self._active] if self._active >= 0 else None

    @property
    def active_dmp(self) -> DMP | None:
        return self._dmps[self.skills.skills[self._active]] if self._active >= 0 else None

    def act(self, state: RobotState, s_t: BlendingState) -> PolicyAction:
        p = np.asarray(state.O_T_EE[:3, 3], dtype=float)
        v = self._vel.update(state.time, p)
        if self._t0 is None:
            self._t0 = self._last_t = state.time
        t = state.time - self._t0
        k = int(np.searchsorted(self._ends_s, t, side="right"))
        order = self.skills.skills
        if k != self._active:
            self._active = k
            self._dmps[order[k]].reset(p, v)
        else:
            dmp = self._dmps[order[k]]
            dmp.state.x *= math.exp(-dmp.tau * max(0.0, state.time - self._last_t))
        self._last_t = state.time
        dmp = self._dmps[order[k]]
        a = dmp.acceleration(dmp.phi_from_state(s_t), p, v)
        if not np.all(np.isfinite(a)):
            a = np.zeros(3)
        return PolicyAction(np.asarray(a, dtype=float), {n: float(i == k) for i, n in enumerate(order)})


# --------------------------------------------------------------------------------- artifacts


def save_baseline(
    policy: SkillSequencePolicy, policies_dir: str | Path, provenance: Mapping[str, Any] | None = None
) -> Path:
    """Write the policy's artifact and metadata under ``policies_dir`` (durably, through
    :func:`pbhw.policy.blend_policy.write_artifact`); returns the .pt path."""
    payload = {
        "format": BASELINE_FORMAT,
        "method": policy.method,
        "task": policy.skills.task,
        "skillset": policy.skills.state_dict(),
        "switch_s": dict(policy.switch_s),
    }
    prov = {"switch_s": dict(policy.switch_s), **dict(provenance or {})}
    pt, _ = write_artifact(policies_dir, policy.method, policy.skills.task, payload, prov)
    return pt


def load_baseline(path: Path, meta: Mapping[str, object]) -> SkillSequencePolicy:
    """Loader for :func:`pbhw.policy.interface.register_loader`: the policy from its artifact file."""
    state = read_policy_file(path, BASELINE_FORMAT)
    method, task = str(meta.get("method")), str(meta.get("task"))
    check_artifact_metadata(dict(state), method, task, path)  # the .pt agrees with its .json
    try:
        skills = SkillSet.from_state_dict(state["skillset"], f"{path}:skillset")
        return SkillSequencePolicy(method, skills, state["switch_s"])
    except ConfigError as exc:
        raise PolicyArtifactError(f"{path}: {exc}") from exc


def register_loaders() -> None:
    """Register the loaders of baseline 1 and 2 with :mod:`pbhw.policy.interface`."""
    for method in BASELINES:
        register_loader(method, load_baseline)


register_loaders()


def baseline1(skills: SkillSet) -> SkillSequencePolicy:
    """Baseline 1: every skill for its mean demonstrated duration."""
    return SkillSequencePolicy("baseline1", skills, {n: skills.durations_s[n] for n in skills.skills[:-1]})


