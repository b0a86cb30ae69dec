"""Fitting a DMP to demonstrations (:meth:`pbhw.policy.dmp.DMP.fit`): the goals and target
priors extracted from the demonstrations, each demonstration's rows of the ridge regression of
eq. 1–2 (held at rest at its end), and the per-axis ridge solve for the weights.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import numpy as np

from pbhw.errors import ConfigError
from pbhw.policy.demonstration import Demonstration
from pbhw.policy.skill_spec import OUT_DIM, Skill
from pbhw.samples import FloatArray

if TYPE_CHECKING:
    from pbhw.policy.dmp import DMP


def check_fit_inputs(skill: Skill, demos: Sequence[Demonstration], feature_ridge: Mapping[str, float] | None) -> None:
    """ConfigError unless there are demonstrations, every ``feature_ridge`` key is a feature of
    ``skill`` with a multiplier >= 0, and every demonstration records every source entry."""
    if not demos:
        raise ConfigError("dmp.fit", "no demonstrations")
    names = [f.name for f in skill.features]
    for name, mult in (feature_ridge or {}).items():
        if name not in names:
            raise ConfigError(f"dmp.fit.feature_ridge.{name}", f"not a feature of {skill.name}; valid: {names}")
        if not mult >= 0:
            raise ConfigError(f"dmp.fit.feature_ridge.{name}", f"must be >= 0, got {mult}")
    for i, d in enumerate(demos):
        missing = [s for s in skill.sources if s not in d.features]
        if missing:
            raise ConfigError(f"dmp.fit.demos[{i}]", f"missing features {missing}")


def extract_goals(skill: Skill, demos: Sequence[Demonstration]) -> tuple[dict[str, FloatArray], dict[str, FloatArray]]:
    """Goal values and target priors of ``skill`` from demonstrations (units of the entries).

    * goal-error entries (b_g, f_g, p_g): the mean over demonstrations of the value at the
      ending event (:meth:`Demonstration.final_value`: the switch tick, else the last valid
      sample);
    * target entries (d^f, d^n): the prior, the mean sensed target y + d over all valid
      samples [m].

    Raises ConfigError naming the skill if a demonstration never has a valid goal-error value.
    """
    goals: dict[str, FloatArray] = {}
    targets: dict[str, FloatArray] = {}
    for src in skill.target_sources:
        g = np.concatenate([(d.y + d.features[src])[d.valid(src)] for d in demos])
        if len(g):
            targets[src] = np.mean(g, axis=0)
    for src in skill.goal_sources:
        finals = []
        for i, d in enumerate(demos):
            f = d.final_value(src)
            if f is None:
                raise ConfigError(f"dmp.fit.{skill.name}.demos[{i}]", f"no valid {src} sample")
            finals.append(f)
        goals[src] = np.mean(finals, axis=0)
    return goals, targets


def regression_rows(dmp: DMP, d: Demonstration, phi: FloatArray, hold_T: float) -> tuple[FloatArray, FloatArray]:
    """One demonstration's part of the regression: the regressors φ_i(t) · basis(x(t)),
    (N', n_phi (K + 1)), and the residual target (ÿ − spring) / τ² − fixed attractor-gain term,
    (N', 3), from its clipped φ (N, n_phi); N' = N + hold_T × T / dt samples held at rest."""
    t2 = dmp.tau**2
    yd, ydd = d.derivatives()
    y = d.y
    nh = round(hold_T * dmp.skill.duration_s / d.dt_s) if hold_T > 0 else 0
    if nh:
        y = np.concatenate([y, np.repeat(y[-1:], nh, axis=0)])
        yd = np.concatenate([yd, np.zeros((nh, OUT_DIM))])
        ydd = np.concatenate([ydd, np.zeros((nh, OUT_DIM))])
        phi = np.concatenate([phi, np.repeat(phi[-1:], nh, axis=0)])
    x = dmp.phase(np.arange(len(y), dtype=float) * d.dt_s)
    basis = dmp.basis(x)
    fixed = np.einsum("ni,idk,nk->nd", phi, dmp.prior_weights, basis)
    f_target = (ydd - dmp.alpha_z * (dmp.beta_z * t2 * (y[0] - y) - dmp.tau * yd)) / t2 - fixed
    return (phi[:, :, None] * basis[:, None, :]).reshape(len(x), -1), f_target


def ridge_weights(
    rows: Sequence[FloatArray],
    targets_f: Sequence[FloatArray],
    skill: Skill,
    n_basis: int,
    ridge: float,
    feature_ridge: Mapping[str, float] | None,
    target_cross_terms: bool,
) -> FloatArray:
    """Weights W (n_phi, 3, K + 1) solving the stacked regression per output axis with the
    Tikhonov term ``ridge`` × mean(diag AᵀA) (× ``feature_ridge`` per feature), without the
    other axes' target components unless ``target_cross_terms`` (see :meth:`pbhw.policy.dmp.DMP.fit`)."""
    A = np.concatenate(rows)
    B = np.concatenate(targets_f)
    AtA = A.T @ A
    nk = n_basis + 1
    per_row = np.ones(skill.n_phi)
    for f in skill.features:
        per_row[skill.slices()[f.name]] = (feature_ridge or {}).get(f.name, 1.0)
    lam = ridge * max(float(np.mean(np.diag(AtA))), 1e-300) * np.repeat(per_row, nk)
    W = np.zeros((skill.n_phi * nk, OUT_DIM))  # (n_phi (K+1), 3)
    for axis in range(OUT_DIM):
        # Output axis's regressors: every feature row, except the other axes' target components
        # unless cross terms are wanted (a target offset along x shapes the path along x).
        keep = np.ones(skill.n_phi, dtype=bool)
        if not target_cross_terms:
            for f in skill.features:
                if f.kind == "target":
                    i0 = skill.slices()[f.name].start
                    keep[i0 : i0 + OUT_DIM] = np.arange(OUT_DIM) == axis
        cols = np.repeat(keep, nk)
        sub = AtA[np.ix_(cols, cols)]
        W[cols, axis] = np.linalg.solve(sub + np.diag(lam[cols]), A[:, cols].T @ B[:, axis])
    return W.reshape(skill.n_phi, nk, OUT_DIM).transpose(0, 2, 1).copy()
