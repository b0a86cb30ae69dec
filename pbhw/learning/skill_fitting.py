"""Skills fitted from demonstrations: one DMP per skill by ridge regression, and the
demonstration segments and durations they come from.

Fitting (:func:`fit_skill`). One :class:`pbhw.policy.dmp.DMP` per skill by the ridge regression of
:meth:`pbhw.policy.dmp.DMP.fit` over that skill's segment of every successful demonstration
(:mod:`pbhw.learning.demonstrator`), sampled at the policy period. The regression target is the
acceleration to command (the DMP's output is the desired acceleration handed to the OSC):
in free space the measured ÿ; for the contact skills (contact and the final skill) the
``"press"`` action — along z the free-drive equivalent ÿ − Λ⁻¹ f_c (what pushes into the part),
laterally the measured ÿ — with a stiffer spring (:data:`CONTACT_ALPHA_Z`) that holds the
lateral position (see :meth:`pbhw.learning.recorded_demonstration.RecordedDemonstration.action` for why). Goals
(b_g, f_g, p_g) are the mean over the demonstrations of the value at the tick that ended the
skill (for contact the touch tick); invalid samples are held / neutralised exactly as the
closed loop does (:class:`pbhw.policy.feature_hold.FeatureHold`, :meth:`pbhw.policy.dmp.DMP.demo_phi`). Reach and
adjust are goal-relative: their distance feature moves the attractor to the sensed target
(:mod:`pbhw.policy.dmp`).

The ``"press"`` action and the stiffer spring are what keep the final press on the tab (the
figures before and after: docs/experiments.md, section "Training the shipped policies: what was
tried"). Running the skills in closed loop is the evaluation's trial protocol with
:class:`pbhw.policy.skill_sequence_policy.SkillSequencePolicy` (baseline 1 and 2), not a loop here.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from pbhw.errors import ConfigError
from pbhw.learning.recorded_demonstration import ActionKind, RecordedDemonstration
from pbhw.policy.demonstration import Demonstration
from pbhw.policy.dmp import DMP
from pbhw.policy.skill_spec import SKILLS, Skill
from pbhw.tasks import task_skills

POLICY_PERIOD_S = 0.01
"""Default policy step [s] (the sim's force-feature rate, 100 Hz)."""


# --------------------------------------------------------------------------------- fitting


CONTACT_SKILLS = frozenset({"contact", "open_cap", "turn_dial", "turn_breaker"})
"""Skills that end in or work in contact: imitated with the ``"press"`` action and the stiffer
spring :data:`CONTACT_ALPHA_Z`."""

CONTACT_ALPHA_Z = 50.0
"""α_z of the contact skills (25 for the free-space ones). The spring α_z β_z τ² (y_0 − y) is
the primitive's only lateral hold in contact (its forcing is fitted to the demonstrated lateral
*motion*, not to the part's reaction, see :meth:`RecordedDemonstration.action`): with α_z = 25
it is 10 /s² for the 2 s press (a 2 cm slip costs 0.2 m/s², against ~2.5 m/s² of lateral shove
from the tab), with 50 four times that (measured: docs/experiments.md)."""


FEATURE_RIDGE: dict[str, dict[str, float]] = {"reach": {"b_f_err": 1e4}}
"""Per skill, ridge multipliers of features (:meth:`pbhw.policy.dmp.DMP.fit`'s ``feature_ridge``).
Reach's image-box feedback b_g^f − b_c^f is nearly collinear with its target feature d^f on the
demonstrations, and the plain ridge split the motion between them, so that from the start
cube's low corner (the box seen at a grazing angle) the box term drove the reach past the part.
Penalised 10⁴× harder, d^f carries the motion and the box only what d^f cannot (figures:
docs/experiments.md)."""


def default_action(skill: str) -> ActionKind:
    """The regression target of a skill: ``"press"`` for the contact skills, else
    ``"measured"`` (free space: the equivalent would add only the force sensor's noise)."""
    return "press" if skill in CONTACT_SKILLS else "measured"


def skill_demonstrations(
    recorded: Sequence[RecordedDemonstration],
    skill: str,
    period_s: float = POLICY_PERIOD_S,
    action: ActionKind | None = None,
) -> list[Demonstration]:
    """The ``skill`` segment of each recording as a :class:`Demonstration` (raw features).

    ``action`` (:meth:`RecordedDemonstration.action`; default :func:`default_action`):
    ``"measured"`` imitates the measured ÿ; ``"equivalent"`` imitates ÿ − Λ⁻¹ f_c, the
    acceleration a controller must command to reproduce the demonstrated motion *and* its
    contact force (available on the bench in free-drive too); ``"press"`` the same along z but the measured ÿ
    laterally; ``"commanded"`` the operator's command (sim only; it also carries the operator's
    PD corrections and tremor, which fit worse)."""
    kind = default_action(skill) if action is None else action
    return [r.skill_demonstration(skill, period_s, kind) for r in recorded if skill in r.segments]


def fit_skill(
    skill: str | Skill,
    demos: Sequence[Demonstration],
    *,
    ridge: float = 1e-3,
    n_basis: int = 10,
    period_s: float = POLICY_PERIOD_S,
    hold_T: float = 0.0,
    alpha_z: float | None = None,
) -> DMP:
    """One DMP for ``skill`` by ridge regression over ``demos`` (see the module docstring).

    Args:
        skill: Skill name (``pbhw.policy.skill_spec.SKILLS``) or spec.
        demos: The skill's demonstrations (from :func:`skill_demonstrations`).
        ridge: Relative Tikhonov coefficient of :meth:`DMP.fit`.
        n_basis: Gaussian bases K.
        period_s: Integration sub-step limit [s] (the policy period).
        hold_T: Passed to :meth:`DMP.fit`: 0 (default) fits the segment as recorded (the
            demonstrations end at a skill switch, not at rest).
        alpha_z: Spring gain; default :data:`CONTACT_ALPHA_Z` for the contact skills, 25 else.
    """
    spec = SKILLS[skill] if isinstance(skill, str) else skill
    if not demos:
        raise ConfigError(f"fit.{spec.name}", "no demonstrations")
    if alpha_z is None:
        alpha_z = CONTACT_ALPHA_Z if spec.name in CONTACT_SKILLS else 25.0
    return DMP.fit(
        spec, demos, ridge=ridge, hold_T=hold_T, n_basis=n_basis, max_dt_s=period_s, alpha_z=alpha_z,
        feature_ridge=FEATURE_RIDGE.get(spec.name),
    )  # fmt: skip


def fit_skills(recorded: Sequence[RecordedDemonstration], **kwargs: Any) -> dict[str, DMP]:
    """A DMP per skill of the recordings' task (keyword arguments go to :func:`fit_skill`)."""
    if not recorded:
        raise ConfigError("fit", "no recorded demonstrations")
    task = recorded[0].task
    return {s: fit_skill(s, skill_demonstrations(recorded, s), **kwargs) for s in task_skills(task)}


def reproduction_rmse(dmp: DMP, demo: Demonstration) -> tuple[float, float]:
    """Open-loop reproduction of a demonstration: the DMP integrated from its start with its
    recorded features (held / neutralised as online, :meth:`DMP.demo_phi`) and velocity;
    returns (RMSE [m], RMSE / amplitude)."""
    phi = dmp.demo_phi(demo)
    yd0 = None if demo.yd is None else demo.yd[0]
    _, y, _ = dmp.integrate(phi, demo.t[-1], demo.dt_s, y0=demo.y[0], yd0=yd0)
    rmse = float(np.sqrt(np.mean(np.sum((y - demo.y) ** 2, axis=1))))
    return rmse, rmse / max(demo.amplitude_m, 1e-9)


def per_demonstration_rmse(skill: str | Skill, demos: Sequence[Demonstration], **kwargs: Any) -> list[float]:
    """RMSE / amplitude of each demonstration reproduced by a DMP regressed on it alone
    (:func:`fit_skill` on ``[demo]``, :func:`reproduction_rmse`): how well the primitive can
    represent one demonstration (issue 4: < 1 %). The fit over all demonstrations is their
    mean behaviour; it cannot reproduce each one's random bows and pauses, which no feature
    carries (5–7 % on the scripted sim demonstrations)."""
    return [reproduction_rmse(fit_skill(skill, [d], **kwargs), d)[1] for d in demos]


def mean_path_time_s(recorded: Sequence[RecordedDemonstration], skill: str, fraction: float) -> float:
    """Mean time [s] the ``skill`` segments of ``recorded`` take until their end-effector path
    has covered ``fraction`` (0–1] of its length (1: the whole segment, its duration)."""
    if not 0.0 < fraction <= 1.0:
        raise ConfigError("path_fraction", f"must be in (0, 1], got {fraction}")
    times = []
    for demo in skill_demonstrations(recorded, skill):
        steps = np.linalg.norm(np.diff(demo.y, axis=0), axis=1)
        if fraction == 1.0 or steps.sum() <= 0.0:
            times.append(len(demo.y) * demo.dt_s)
            continue
        covered = np.cumsum(steps) / steps.sum()
        times.append((int(np.argmax(covered >= fraction)) + 1) * demo.dt_s)
    if not times:
        raise ConfigError("path_fraction", f"no {skill!r} segment in the demonstrations")
    return float(np.mean(times))


def mean_durations(recorded: Sequence[RecordedDemonstration]) -> dict[str, float]:
    """Mean demonstrated duration [s] of each skill."""
    out: dict[str, list[float]] = {}
    for r in recorded:
        for s, (i0, i1) in r.segments.items():
            out.setdefault(s, []).append((i1 - i0) * r.period_s)
    return {s: float(np.mean(v)) for s, v in out.items()}
