"""The no-blending ablation (paper Fig. 5): one monolithic DMP over the whole motion, with all
sensor features, imitated from the same demonstrations and refined with REPS.

The skill (:func:`monolithic_skill`) spans the whole demonstration (reach start to the end of
the final skill) with standard duration T = the sum of the task's mean skill durations, and
reads every entry of s_t::

    φ = [d^f (target, 3), 1, b_g^f − b_c^f (4), b_g^n − b_c^n (4), f_g − f_c (3), p_g − p_c (2)]

d^f is the goal-relative target (the attractor moves to the far-plane estimate, as in reach);
the near field enters through its box b^n (d^n as a further fed-back state term made the
closed loop diverge: a wrist joint-velocity violation in every episode); goals are the values
at the end of the demonstrations. The weights start from the ridge regression over all
demonstrations (:func:`pbhw.skill_sequence.fit_skill` on the whole recording) and are refined
by episodic REPS on the same return as the blending strategies
(:class:`pbhw.training_episode.RewardConfig`), through the same trial protocol.

At run time it is a :class:`pbhw.blend_policy.BlendPolicy` with one primitive and a constant
ratio (a one-primitive :class:`~pbhw.blending.TimeBlendingStrategy`: softmax of one logit is
1), so eq. 6 advances its phase by exp(−τΔt) and eq. 7 keeps its start: a plain DMP.
Artifacts have the blend-policy format with method ``no-blend``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pbhw.blend_policy import BlendPolicy, read_policy_file
from pbhw.blend_training import Progress, TrainedBlend, _no_progress, run_reps
from pbhw.blending import TimeBlendingStrategy
from pbhw.demonstrator import ActionKind, RecordedDemonstration, task_skills
from pbhw.dmp import D_SCALE_M, DMP, DMP_FORMAT, F_SCALE_N, HOLD_S, ONE, PX_SCALE, Feature, Skill
from pbhw.errors import ConfigError
from pbhw.policy import PolicyArtifactError, check_artifact_metadata, register_loader
from pbhw.reps import REPS
from pbhw.training_episode import EpisodeRunner

__all__ = [
    "METHOD",
    "NoBlendConfig",
    "fit_monolithic",
    "load_no_blend_policy",
    "monolithic_skill",
    "no_blend_policy",
    "train_no_blend",
]

METHOD = "no-blend"
SKILL_NAME = "whole_motion"


def monolithic_skill(duration_s: float) -> Skill:
    """The whole-motion skill with every sensor feature (see the module docstring)."""
    return Skill(
        SKILL_NAME,
        float(duration_s),
        (
            Feature("d_f", "target", "d_f", 3, D_SCALE_M, float("inf")),
            ONE,
            Feature("b_f_err", "goal_error", "b_f", 4, PX_SCALE, HOLD_S["b_f"]),
            Feature("b_n_err", "goal_error", "b_n", 4, PX_SCALE, HOLD_S["b_n"]),
            Feature("f_c_err", "goal_error", "f_c", 3, F_SCALE_N, HOLD_S["f_c"]),
            Feature("p_c_err", "goal_error", "p_c", 2, PX_SCALE, HOLD_S["p_c"]),
        ),
    )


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
    :func:`pbhw.skill_sequence.fit_skill`."""
    from pbhw.skill_sequence import fit_skill, skill_demonstrations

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


def no_blend_policy(task: str, dmp: DMP) -> BlendPolicy:
    """The run-time policy of the monolithic DMP (one primitive, ratio 1)."""
    return BlendPolicy(METHOD, task, {SKILL_NAME: dmp}, TimeBlendingStrategy(1, 1, dmp.skill.duration_s))


def _dmp_from_state(state: Mapping[str, Any], where: str) -> DMP:
    """The monolithic DMP from :meth:`DMP.state_dict` plus its ``duration_s`` (its skill is
    not one of the shared :data:`pbhw.dmp.SKILLS`, so :meth:`DMP.from_state_dict` cannot
    resolve it)."""
    if state.get("format") != DMP_FORMAT or state.get("skill") != SKILL_NAME:
        raise PolicyArtifactError(f"{where}: expected a {SKILL_NAME!r} DMP, got {state.get('skill')!r}")
    dmp = DMP(
        monolithic_skill(float(state["duration_s"])),
        n_basis=int(state["n_basis"]), alpha_z=float(state["alpha_z"]), beta_z=float(state["beta_z"]),
        width=float(state["width"]), phi_clip=float(state["phi_clip"]), max_dt_s=float(state["max_dt_s"]),
        goals={k: np.asarray(v, dtype=float) for k, v in dict(state["goals"]).items()},
        targets={k: np.asarray(v, dtype=float) for k, v in dict(state["targets"]).items()},
        attractor_gain=float(state["attractor_gain"]),
    )  # fmt: skip
    w = np.asarray(state["weights"], dtype=float)
    if w.shape != dmp.weights.shape:
        raise PolicyArtifactError(f"{where}: weights {w.shape}, expected {dmp.weights.shape}")
    dmp.weights = w.copy()
    return dmp


def policy_state_dict(policy: BlendPolicy) -> dict[str, Any]:
    """The artifact payload: the blend-policy format, the DMP with its duration."""
    payload = policy.state_dict()
    dmp = policy.dmps[SKILL_NAME]
    payload["dmps"][SKILL_NAME]["duration_s"] = float(dmp.skill.duration_s)
    return payload


def load_no_blend_policy(path: Path, meta: Mapping[str, object]) -> BlendPolicy:
    """Loader of ``no-blend`` artifacts (registered with :func:`pbhw.policy.register_loader`)."""
    payload = read_policy_file(path)
    task = str(meta.get("task"))
    check_artifact_metadata(dict(payload), METHOD, task, path)
    dmp = _dmp_from_state(payload["dmps"][SKILL_NAME], f"{path}.dmps.{SKILL_NAME}")
    return no_blend_policy(task, dmp)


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
    progress: Progress = _no_progress,
) -> TrainedBlend:
    """REPS on the monolithic DMP's weights from their regressed values (module docstring);
    checkpointed after every episode, resumable like :func:`pbhw.blend_training.train_time_blending`."""
    cfg = cfg or NoBlendConfig()
    policy = no_blend_policy(task, dmp)
    w0 = dmp.get_params()
    ref = float(np.sqrt(np.mean(w0**2))) or 1.0
    reps = REPS(w0, cfg.init_std_rel * ref, epsilon=cfg.epsilon, min_std=cfg.min_std_rel * ref, seed=seed)
    return run_reps(
        METHOD, task, policy, dmp.set_params, reps, cfg.iterations, cfg.samples, runner,
        config=dataclasses.asdict(cfg), checkpoint=checkpoint, resume=resume, progress=progress,
    )  # fmt: skip


register_loader(METHOD, load_no_blend_policy)
