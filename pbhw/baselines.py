"""The paper's baselines as evaluation policies: the task's skills one after the other.

* **baseline 1**: reach → adjust → contact → final skill in that fixed order, each for a fixed
  duration (the mean demonstrated duration of the skill, :attr:`SkillSet.durations_s`);
* **baseline 2**: the same order, but each skill stops at a trigger time and the next starts;
  the trigger times (the durations of reach, adjust and contact) are learned with REPS on the
  episode return (:func:`train_baseline2`).

Both are a :class:`SkillSequencePolicy` (satisfies :class:`pbhw.policy.Policy`): at a switch the
next skill's DMP is reset with y_0 = the current end-effector position, its velocity and phase
x = 1; every policy step its phase advances by exp(−τ Δt) and its output ÿ (eq. 1) at the
measured position and velocity is the desired acceleration. The final skill runs until the trial
ends. Its "blending ratios" are the one-hot active skill (logged like a blend).

Training and evaluation share one trial loop: :func:`run_episode` runs
:class:`pbhw.eval_protocol.TrialRunner` (start in the cube, reset check, policy phase, retract)
with the policy object in hand, exactly what ``pbhw eval`` runs from the artifact.

Artifacts: ``<policies>/<method>/<task>.pt`` (``torch.load(weights_only=True)``: the skill set
and the switch times) and ``<task>.json`` (``{"format": "pbhw-policy", "method", "task", ...}``
plus provenance: command, seed, commit, metrics). :func:`register_loaders` registers the
loaders of both methods with :func:`pbhw.policy.register_loader`; ``pbhw.policy.load_policy``
imports this module for them.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pbhw.blend_policy import EndEffectorVelocity, read_policy_file, write_artifact
from pbhw.blending_state import BlendingState
from pbhw.dmp import DMP
from pbhw.errors import ConfigError
from pbhw.policy import (
    PolicyAction,
    PolicyArtifactError,
    PolicyContext,
    check_artifact_metadata,
    register_loader,
)
from pbhw.provenance import git_commit, invocation
from pbhw.reps import REPS
from pbhw.samples import RobotState
from pbhw.task_skills import SkillSet
from pbhw.training_curve import TrainingCurve, read_checkpoint, write_checkpoint
from pbhw.training_episode import EpisodeResult, EpisodeRunner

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
    :func:`pbhw.blend_policy.write_artifact`); returns the .pt path."""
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
    """Loader for :func:`pbhw.policy.register_loader`: the policy from its artifact file."""
    state = read_policy_file(path, BASELINE_FORMAT)
    method, task = str(meta.get("method")), str(meta.get("task"))
    check_artifact_metadata(dict(state), method, task, path)  # the .pt agrees with its .json
    try:
        skills = SkillSet.from_state_dict(state["skillset"], f"{path}:skillset")
        return SkillSequencePolicy(method, skills, state["switch_s"])
    except ConfigError as exc:
        raise PolicyArtifactError(f"{path}: {exc}") from exc


def register_loaders() -> None:
    """Register the loaders of baseline 1 and 2 with :mod:`pbhw.policy`."""
    for method in BASELINES:
        register_loader(method, load_baseline)


register_loaders()


# --------------------------------------------------------------------------------- training


def baseline1(skills: SkillSet) -> SkillSequencePolicy:
    """Baseline 1: every skill for its mean demonstrated duration."""
    return SkillSequencePolicy("baseline1", skills, {n: skills.durations_s[n] for n in skills.skills[:-1]})


@dataclass(frozen=True)
class Baseline2Config:
    """REPS on baseline 2's trigger times.

    Attributes:
        iterations: REPS updates.
        samples: Episodes per update.
        epsilon: KL bound [nats].
        init_std_s: Initial std of each duration [s] (mean: the demonstrated durations).
        min_std_s: Floor of the std [s].
        min_duration_s: Durations are clipped at this [s].
    """

    iterations: int = 6
    samples: int = 6
    epsilon: float = 0.5
    init_std_s: float = 0.3
    min_std_s: float = 0.02
    min_duration_s: float = 0.2

    def __post_init__(self) -> None:
        if self.iterations < 1 or self.samples < 2:
            raise ConfigError(
                "baseline2", f"need iterations >= 1 and samples >= 2, got {self.iterations}, {self.samples}"
            )


@dataclass
class TrainedBaseline:
    """A trained baseline: the policy, its training curve, episodes run, wall time [s], REPS stats."""

    policy: SkillSequencePolicy
    curve: TrainingCurve
    episodes: int
    wall_s: float
    stats: dict[str, Any] = field(default_factory=dict)


def train_baseline2(
    skills: SkillSet,
    runner: EpisodeRunner,
    cfg: Baseline2Config | None = None,
    *,
    seed: int = 0,
    checkpoint: str | Path | None = None,
    resume: bool = False,
    progress: Callable[[int, int, EpisodeResult | None], None] | None = None,
) -> TrainedBaseline:
    """Learn baseline 2's trigger times with REPS on the episode return of ``runner``
    (:class:`pbhw.training_episode.EpisodeRunner`: the evaluation's trial protocol on training
    starts; its return rewards success and progress and charges time and peak acceleration).

    The search is over the durations of all skills but the last, starting at the demonstrated
    means; episode ``i · samples + j`` (iteration i, sample j) is trial ``i · samples + j`` of
    the runner. With ``resume`` and an existing ``checkpoint`` (JSON, written after every
    episode) training continues after the last finished episode. The result's policy uses the
    final REPS mean.
    """
    cfg = cfg or Baseline2Config()
    names = list(skills.skills[:-1])
    reps = REPS([skills.durations_s[n] for n in names], cfg.init_std_s, cfg.epsilon, cfg.min_std_s, seed=seed)
    curve = TrainingCurve("baseline2", skills.task)
    batch: list[list[float]] = []
    returns: list[float] = []
    kls: list[float] = []
    wall0, wall_before = time.perf_counter(), 0.0
    if resume and checkpoint is not None and Path(checkpoint).exists():
        doc = read_checkpoint(checkpoint, "baseline2", skills.task)
        reps = REPS.from_state_dict(doc["reps"])
        curve = TrainingCurve.from_json(doc["curve"])
        batch, returns, kls = doc["batch"], doc["returns"], doc["kl"]
        wall_before = float(doc["wall_s"])

    def save() -> None:
        if checkpoint is not None:
            write_checkpoint(
                checkpoint,
                {
                    "kind": "baseline2", "task": skills.task, "config": asdict(cfg), "reps": reps.state_dict(),
                    "curve": curve.to_json(), "batch": batch, "returns": returns, "kl": kls,
                    "wall_s": wall_before + time.perf_counter() - wall0,
                },
            )  # fmt: skip

    def policy_at(theta: Sequence[float]) -> SkillSequencePolicy:
        durations = np.maximum(np.asarray(theta, dtype=float), cfg.min_duration_s)
        return SkillSequencePolicy("baseline2", skills, dict(zip(names, durations.tolist(), strict=True)))

    total = cfg.iterations * cfg.samples
    if progress is not None:
        progress(len(curve.rows), total, None)
    while reps.iteration < cfg.iterations:
        if not batch:
            batch = reps.ask(cfg.samples).tolist()
            returns = []
        todo = range(len(returns), cfg.samples)
        first = reps.iteration * cfg.samples
        for result, _ in runner.run_batch([(first + j, batch[j]) for j in todo], policy_at):
            returns.append(result.ret)
            curve.add(reps.iteration, result)
            save()
            if progress is not None:
                progress(len(curve.rows), total, result)
        upd = reps.tell(np.maximum(np.asarray(batch), cfg.min_duration_s), np.asarray(returns))
        kls.append(upd.kl)
        batch, returns = [], []
        save()
    return TrainedBaseline(
        policy_at(reps.mean.tolist()), curve, len(curve.rows), wall_before + time.perf_counter() - wall0,
        {"kl_per_update": kls, "final_std_s": reps.std.tolist(), "switch_s": reps.mean.tolist()},
    )  # fmt: skip


def provenance(**extra: Any) -> dict[str, Any]:
    """The standard provenance (command line, commit) plus ``extra``."""
    return {"command": invocation(), "commit": git_commit(), **extra}
