"""Baseline 2's training: REPS on the trigger times of the skill sequence
(:class:`pbhw.policy.skill_sequence_policy.SkillSequencePolicy`) on the episode return.

Training and evaluation share one trial loop: :class:`pbhw.learning.training_episode.EpisodeRunner`
runs :class:`pbhw.evaluation.trial_runner.TrialRunner` (start in the cube, reset check, policy phase,
retract) with the policy object in hand, exactly what ``pbhw eval`` runs from the artifact.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pbhw.errors import ConfigError
from pbhw.learning.reps import REPS
from pbhw.learning.training_curve import TrainingCurve, read_checkpoint, write_checkpoint
from pbhw.learning.training_episode import EpisodeResult, EpisodeRunner
from pbhw.policy.skill_sequence_policy import SkillSequencePolicy
from pbhw.policy.skill_set import SkillSet
from pbhw.provenance import git_commit, invocation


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
    (:class:`pbhw.learning.training_episode.EpisodeRunner`: the evaluation's trial protocol on training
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
