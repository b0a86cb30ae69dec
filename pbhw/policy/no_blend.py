"""The no-blending ablation's run-time policy (paper Fig. 5): one monolithic DMP over the whole
motion, with all sensor features (:func:`monolithic_skill`).

φ = [d^f (target, 3), 1, b_g^f − b_c^f (4), b_g^n − b_c^n (4), f_g − f_c (3), p_g − p_c (2)]

It is a :class:`pbhw.policy.blend_policy.BlendPolicy` with one primitive and a constant ratio (a
one-primitive :class:`~pbhw.policy.time_blending.TimeBlendingStrategy`: softmax of one logit is 1), so
eq. 6 advances its phase by exp(−τΔt) and eq. 7 keeps its start: a plain DMP. Artifacts have the
blend-policy format with method ``no-blend``; its training is :mod:`pbhw.learning.no_blend_training`.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from pbhw.policy.blend_policy import BlendPolicy, read_policy_file
from pbhw.policy.dmp import DMP, DMP_FORMAT
from pbhw.policy.interface import PolicyArtifactError, check_artifact_metadata, register_loader
from pbhw.policy.skill_spec import D_SCALE_M, F_SCALE_N, HOLD_S, ONE, PX_SCALE, Feature, Skill
from pbhw.policy.time_blending import TimeBlendingStrategy

__all__ = ["METHOD", "SKILL_NAME", "load_no_blend_policy", "monolithic_skill", "no_blend_policy", "policy_state_dict"]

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


def no_blend_policy(task: str, dmp: DMP) -> BlendPolicy:
    """The run-time policy of the monolithic DMP (one primitive, ratio 1)."""
    return BlendPolicy(METHOD, task, {SKILL_NAME: dmp}, TimeBlendingStrategy(1, 1, dmp.skill.duration_s))


def _dmp_from_state(state: Mapping[str, Any], where: str) -> DMP:
    """The monolithic DMP from :meth:`DMP.state_dict` plus its ``duration_s`` (its skill is
    not one of the shared :data:`pbhw.policy.skill_spec.SKILLS`, so :meth:`DMP.from_state_dict` cannot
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
    """Loader of ``no-blend`` artifacts (registered with :func:`pbhw.policy.interface.register_loader`)."""
    payload = read_policy_file(path)
    task = str(meta.get("task"))
    check_artifact_metadata(dict(payload), METHOD, task, path)
    dmp = _dmp_from_state(payload["dmps"][SKILL_NAME], f"{path}.dmps.{SKILL_NAME}")
    return no_blend_policy(task, dmp)


register_loader(METHOD, load_no_blend_policy)
