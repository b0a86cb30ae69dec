"""What the blend trainers share (paper section III-D): the trained result, the progress
callback, the REPS loop over a policy's parameters (the time strategy's θ, the monolithic DMP's
weights), and scoring a trained policy on training starts.

The trainers: :mod:`pbhw.learning.time_blend_training` (REPS on the time strategy, eq. 4) and
:mod:`pbhw.learning.state_blend_training` (SAC on s_t, eq. 5). How they work and why the
defaults are what they are: docs/training.md and docs/experiments.md.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pbhw.learning.reps import REPS
from pbhw.learning.training_curve import TrainingCurve, read_checkpoint, write_checkpoint
from pbhw.learning.training_episode import EpisodeResult, EpisodeRunner
from pbhw.policy.blend_policy import BlendPolicy
from pbhw.samples import FloatArray

Progress = Callable[[int, int, EpisodeResult | None], None]
"""Called as (episodes done, episodes total, last result) after every episode."""


@dataclass
class TrainedBlend:
    """What a blending trainer returns: the policy, its curve and summary figures."""

    policy: BlendPolicy
    curve: TrainingCurve
    episodes: int
    wall_s: float
    extra: dict[str, Any] = field(default_factory=dict)


def no_progress(done: int, total: int, result: EpisodeResult | None) -> None:
    return None


def run_reps(
    kind: str,
    task: str,
    policy: BlendPolicy,
    apply: Callable[[FloatArray], None],
    reps: REPS,
    iterations: int,
    samples: int,
    runner: EpisodeRunner,
    *,
    config: Mapping[str, Any] | None = None,
    checkpoint: str | Path | None = None,
    resume: bool = False,
    progress: Progress = no_progress,
) -> TrainedBlend:
    """Episodic REPS over whatever ``apply(θ)`` sets in ``policy``: ``iterations`` updates of
    ``samples`` episodes each, episode ``i·samples + j`` (iteration i, sample j) being trial
    index ``i·samples + j`` of ``runner``. The JSON ``checkpoint`` (kind, task, REPS state, the
    current batch and its returns, the curve) is written after every episode; with ``resume``
    an existing one is continued from its last finished episode, bit for bit. At the end
    ``apply`` gets the search mean."""
    curve = TrainingCurve(kind, task)
    batch: list[list[float]] = []
    returns: list[float] = []
    kls: list[float] = []
    wall0, wall_before = time.perf_counter(), 0.0
    if resume and checkpoint is not None and Path(checkpoint).exists():
        doc = read_checkpoint(checkpoint, kind, task)
        reps = REPS.from_state_dict(doc["reps"])
        curve = TrainingCurve.from_json(doc["curve"])
        batch, returns, kls, wall_before = doc["batch"], doc["returns"], doc["kl"], float(doc["wall_s"])
    total = iterations * samples

    def save() -> None:
        if checkpoint is not None:
            write_checkpoint(
                checkpoint,
                {
                    "kind": kind, "task": task, "config": dict(config or {}), "reps": reps.state_dict(),
                    "curve": curve.to_json(), "batch": batch, "returns": returns, "kl": kls,
                    "wall_s": wall_before + time.perf_counter() - wall0,
                },
            )  # fmt: skip

    def sample(theta: Sequence[float]) -> BlendPolicy:
        apply(np.asarray(theta))
        return policy

    progress(len(curve.rows), total, None)
    while reps.iteration < iterations:
        if not batch:
            batch = reps.ask(samples).tolist()
            returns = []
        first = reps.iteration * samples
        for result, _ in runner.run_batch([(first + j, batch[j]) for j in range(len(returns), samples)], sample):
            returns.append(result.ret)
            curve.add(reps.iteration, result)
            save()
            progress(len(curve.rows), total, result)
        kls.append(reps.tell(np.asarray(batch), np.asarray(returns)).kl)
        batch, returns = [], []
        save()
    apply(reps.mean)
    return TrainedBlend(
        policy, curve, len(curve.rows), wall_before + time.perf_counter() - wall0,
        {"kl_per_update": kls, "final_std_mean": float(np.mean(reps.std)), "reps_iterations": reps.iteration},
    )  # fmt: skip


def evaluate_policy(policy: BlendPolicy, runner: EpisodeRunner, indices: Sequence[int]) -> list[EpisodeResult]:
    """Episodes of ``policy`` (deterministic) at the given trial indices of ``runner``."""
    return [runner.run(policy, i) for i in indices]


def success_rate(results: Sequence[EpisodeResult]) -> float:
    return float(np.mean([r.success for r in results])) if results else math.nan
