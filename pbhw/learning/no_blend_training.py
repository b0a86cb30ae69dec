"""Training of the no-blending ablation (paper Fig. 5): the monolithic DMP
(:mod:`pbhw.policy.no_blend`) imitated from the same demonstrations and refined with REPS.

The skill spans the whole demonstration (reach start to the end of the final skill) with standard
duration T = the sum of the task's mean skill durations, and reads every entry of s_t. d^f is the
goal-relative target (the attractor moves to the far-plane estimate, as in reach); the near field
enters through its box b^n (d^n as a fed-back state term made the closed loop diverge,
docs/experiments.md); goals are the values at the end of the demonstrations. The weights start
from the ridge regression over all demonstrations (:func:`pbhw.learning.skill_fitting.fit_skill`
on the whole recording) and are refined by episodic REPS on the same return as the blending
strategies (:class:`pbhw.learning.training_episode.RewardConfig`), through the same trial protocol.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pbhw.errors import ConfigError
from pbhw.learning.blend_training import Progress, TrainedBlend, no_progress, run_reps
from pbhw.learning.recorded_demonstration import ActionKind, RecordedDemonstration
from pbhw.learning.reps import REPS
from pbhw.learning.training_episode import EpisodeRunner
from pbhw.policy.dmp import DMP
from pbhw.policy.no_blend import METHOD, SKILL_NAME, monolithic_skill, no_blend_policy
from pbhw.tasks import task_skills

__all__ = ["NoBlendConfig", "fit_monolithic", "train_no_blend"]


def fit_monolithic(
    recorded: Sequence[RecordedDemonstration],
    *,
    n_basis: int = 40,
    alpha_z: float = 50.0,
    action: ActionKind = "press",
    **kwargs: Any,
) -> DMP:
    """The monolithic DMP by ridge regression over the whole of each demonstration (from the
    first tick of reach to the last of the final skill); T is the mean demonstrated whole
    duration. ``n_basis`` Gaussian bases over the whole motion (10 per skill, 17·3·41 = 2091
    weights), the contact skills' stiffer spring ``alpha_z`` (a softer spring with fewer bases
    failed, docs/experiments.md); the regression target is the ``"press"`` action (measured ÿ
    laterally, the free-drive equivalent along z, so the motion ends pushing into the part,
    :meth:`RecordedDemonstration.action`); further keyword arguments go to
    :func:`pbhw.learning.skill_fitting.fit_skill`."""
    from pbhw.learning.skill_fitting import fit_skill, skill_demonstrations

    if not recorded:
        raise ConfigError("train.no-blend", "no recorded demonstrations")
    order = task_skills(recorded[0].task)
    whole = []
    for r in recorded:
        missing = [s for s in order if s not in r.segments]
        if missing:
            raise ConfigError("train.no-blend", f"{r.path}: no segment for {missing}")
        whole.append(dataclasses.replace(r, segments={SKILL_NAME: (r.segments[order[0]][0], r.segments[order[-1]][1])}))
    duration = float(np.mean([(w.segments[SKILL_NAME][1] - w.segments[SKILL_NAME][0]) * w.period_s for w in whole]))
    skill = monolithic_skill(duration)
    demos = skill_demonstrations(whole, SKILL_NAME, action=action)
    return fit_skill(skill, demos, n_basis=n_basis, alpha_z=alpha_z, **kwargs)


@dataclasses.dataclass(frozen=True)
class NoBlendConfig:
    """REPS over the monolithic DMP's weights.

    Attributes:
        iterations: REPS updates.
        samples: Episodes per update.
        epsilon: KL bound [nats].
        init_std_rel: Initial search σ as a fraction of the RMS of the regressed weights.
        min_std_rel: Floor of σ, same reference.
    """

    iterations: int = 6
    samples: int = 8
    epsilon: float = 0.5
    init_std_rel: float = 0.1
    min_std_rel: float = 0.005

    def __post_init__(self) -> None:
        if self.iterations < 1 or self.samples < 2 or not self.init_std_rel > 0:
            raise ConfigError("train.no-blend", "need iterations >= 1, samples >= 2 and init_std_rel > 0")


def train_no_blend(
    task: str,
    dmp: DMP,
    runner: EpisodeRunner,
    cfg: NoBlendConfig | None = None,
    *,
    seed: int = 0,
    checkpoint: str | Path | None = None,
    resume: bool = False,
    progress: Progress = no_progress,
) -> TrainedBlend:
    """REPS on the monolithic DMP's weights from their regressed values (module docstring);
    checkpointed after every episode, resumable like :func:`pbhw.learning.time_blend_training.train_time_blending`."""
    cfg = cfg or NoBlendConfig()
    policy = no_blend_policy(task, dmp)
    w0 = dmp.get_params()
    ref = float(np.sqrt(np.mean(w0**2))) or 1.0
    reps = REPS(w0, cfg.init_std_rel * ref, epsilon=cfg.epsilon, min_std=cfg.min_std_rel * ref, seed=seed)
    return run_reps(
        METHOD, task, policy, dmp.set_params, reps, cfg.iterations, cfg.samples, runner,
        config=dataclasses.asdict(cfg), checkpoint=checkpoint, resume=resume, progress=progress,
    )  # fmt: skip
