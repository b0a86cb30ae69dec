"""The time-dependent blending strategy's training (paper eq. 4): episodic REPS
(:class:`pbhw.learning.reps.REPS`) over θ (L·M values) on the episode return
(:class:`~pbhw.learning.training_episode.RewardConfig`), through the evaluation's trial protocol.

The search starts at the *sequential prior* (:func:`sequential_theta`): at each basis centre the
skill that a fixed schedule of the skill durations (baseline 1's order and durations) would be
running gets logit ``prior_logit``, the others 0; REPS then learns where to overlap, shorten or
hold skills. Checkpointed after every episode, resumed bit for bit. Why the defaults:
docs/experiments.md.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from pbhw.errors import ConfigError
from pbhw.learning.blend_training import Progress, TrainedBlend, no_progress, run_reps
from pbhw.learning.reps import REPS
from pbhw.learning.training_episode import EpisodeRunner
from pbhw.policy.blend_policy import BlendPolicy
from pbhw.policy.dmp import DMP
from pbhw.policy.time_blending import TimeBlendingStrategy
from pbhw.samples import FloatArray


def sequential_theta(strategy: TimeBlendingStrategy, durations_s: Sequence[float], prior_logit: float) -> FloatArray:
    """θ (L·M,) that reproduces a fixed schedule: at basis centre c_l the skill m whose slot
    [Σ_{<m} T, Σ_{≤m} T) holds c_l (the last skill beyond the end) gets ``prior_logit``."""
    if len(durations_s) != strategy.n_primitives:
        raise ConfigError("train.durations", f"{len(durations_s)} durations for {strategy.n_primitives} skills")
    ends = np.cumsum(np.asarray(durations_s, dtype=float))
    theta = np.zeros((strategy.n_bases, strategy.n_primitives))
    for i_basis, c in enumerate(strategy.centres_s):
        m = min(int(np.searchsorted(ends, c, side="right")), strategy.n_primitives - 1)
        theta[i_basis, m] = prior_logit
    return theta.reshape(-1)


@dataclass(frozen=True)
class TimeBlendConfig:
    """REPS over the time-blending parameters.

    Measured figures for the defaults below and the alternatives tried: docs/experiments.md,
    section "Training the shipped policies: what was tried".

    Attributes:
        n_bases: L, time bases over the schedule.
        iterations: REPS updates.
        samples: Episodes per update.
        epsilon: KL bound per update [nats].
        init_std: Initial search standard deviation of every θ_{l,m}.
        min_std: Floor of the search standard deviation.
        prior_logit: Logit of the scheduled skill in the initial mean (:func:`sequential_theta`).
            It must be sharp (a few % of another skill's output starts the press off the tab),
            and the search is kept local (σ 0.5, ε 0.3, batches of 8).
        horizon_scale: The bases span this multiple of the summed skill durations.
        reach_path_fraction: The prior's schedule hands over from reach when the
            demonstrations' reach had covered this fraction of its path
            (:func:`pbhw.learning.skill_fitting.mean_path_time_s`; 1: at its demonstrated end, 2.17 s on
            open_cap, of which the last half second is still; the other skills keep their
            demonstrated durations). Handing over at the demonstrated end made the trained blend
            slower than baseline 1; the default, 0.5, goes with a shorter adjust and contact
            (``contact_scale``).
        adjust_scale: The prior's schedule holds adjust this multiple of its demonstrated
            duration (1: as demonstrated, 1.49 s on open_cap).
        contact_scale: The same for contact (0.71 s on open_cap). The defaults (reach at 0.5 of
            its path, adjust 0.84, contact 0.42: 1.06 / 1.25 / 0.30 s on open_cap) hand contact
            over before the touch, so the transfers' final skills start above the object and
            need their own search in this chain (:data:`pbhw.learning.presets.REFINED_IN_CHAIN`).
    """

    n_bases: int = 16
    iterations: int = 8
    samples: int = 8
    epsilon: float = 0.3
    init_std: float = 0.5
    min_std: float = 0.05
    prior_logit: float = 8.0
    horizon_scale: float = 1.0
    reach_path_fraction: float = 0.5
    adjust_scale: float = 0.84
    contact_scale: float = 0.42

    def __post_init__(self) -> None:
        if self.n_bases < 1 or self.iterations < 1 or self.samples < 2:
            raise ConfigError("train.blend-time", "need n_bases >= 1, iterations >= 1 and samples >= 2")
        if not 0.0 < self.reach_path_fraction <= 1.0:
            raise ConfigError(
                "train.blend-time.reach_path_fraction", f"must be in (0, 1], got {self.reach_path_fraction}"
            )
        for name in ("adjust_scale", "contact_scale"):
            if not 0.0 < getattr(self, name) <= 4.0:
                raise ConfigError(f"train.blend-time.{name}", f"must be in (0, 4], got {getattr(self, name)}")


def time_strategy(durations_s: Sequence[float], cfg: TimeBlendConfig) -> TimeBlendingStrategy:
    """The time strategy over the schedule of ``durations_s`` [s], at its sequential prior."""
    horizon = float(np.sum(durations_s)) * cfg.horizon_scale
    strategy = TimeBlendingStrategy(len(durations_s), cfg.n_bases, horizon)
    strategy.theta = sequential_theta(strategy, durations_s, cfg.prior_logit)
    return strategy


def train_time_blending(
    task: str,
    dmps: Mapping[str, DMP],
    durations_s: Mapping[str, float],
    runner: EpisodeRunner,
    cfg: TimeBlendConfig | None = None,
    *,
    seed: int = 0,
    checkpoint: str | Path | None = None,
    resume: bool = False,
    progress: Progress = no_progress,
) -> TrainedBlend:
    """REPS on θ of the time strategy over ``dmps``, from the sequential prior of
    ``durations_s`` (module docstring; episodes, checkpoints and resume as in :func:`run_reps`)."""
    cfg = cfg or TimeBlendConfig()
    strategy = time_strategy([durations_s[s] for s in dmps], cfg)
    policy = BlendPolicy("blend-time", task, dmps, strategy)
    reps = REPS(strategy.theta, cfg.init_std, epsilon=cfg.epsilon, min_std=cfg.min_std, seed=seed)

    def apply(theta: FloatArray) -> None:
        strategy.theta = theta

    return run_reps(
        "blend-time", task, policy, apply, reps, cfg.iterations, cfg.samples, runner,
        config=asdict(cfg), checkpoint=checkpoint, resume=resume, progress=progress,
    )  # fmt: skip
