"""Holding briefly invalid features: a skill's entries keep their last valid value (a target as
its sensed position in the base frame) within their hold limits, online and when preparing
demonstrations, so that both see the same φ.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
from numpy.typing import ArrayLike

from pbhw.policy.skill_spec import OUT_DIM, Skill
from pbhw.samples import FloatArray


class FeatureHold:
    """Holds each entry's last valid value while it is briefly invalid (per skill, online and
    when preparing demonstrations, so both see the same features).

    Per source entry the hold limit is the largest ``hold_s`` of the skill's features reading
    it. The held value's age is the entry's age when seen plus the time since; within the
    limit the value is used as valid, beyond it the entry is invalid (neutral feature). A
    target entry (d = g − y) is held as the sensed target g = y + d [m] in the base frame and
    returned as d = g − y at the current y. Before a target was ever seen, ``priors`` (the mean
    target of the demonstrations, age ∞) stands in for it.
    """

    def __init__(self, skill: Skill, priors: Mapping[str, ArrayLike] | None = None) -> None:
        self.skill = skill
        self.priors = {k: np.asarray(v, dtype=float).reshape(OUT_DIM) for k, v in (priors or {}).items()}
        self.limit_s: dict[str, float] = {}
        for f in skill.features:
            if f.source is not None:
                self.limit_s[f.source] = max(self.limit_s.get(f.source, 0.0), f.hold_s)
        self._targets = set(skill.target_sources)
        self._last: dict[str, tuple[FloatArray, float]] = {}  # src -> (value, time of its measurement)
        self.age_s: dict[str, float] = {}
        """Age [s] of each entry's value at the last update (∞: prior or none)."""

    def clear(self) -> None:
        """Forget the held values (a new episode or primitive start)."""
        self._last.clear()
        self.age_s.clear()

    def update(
        self,
        t_s: float,
        raw: Mapping[str, ArrayLike],
        valid: Mapping[str, bool],
        y: ArrayLike,
        ages_s: Mapping[str, float] | None = None,
    ) -> tuple[dict[str, FloatArray], dict[str, bool]]:
        """Values and validity to build φ from at time ``t_s`` [s] with the end effector at
        ``y`` [m]: valid entries pass (and are remembered), invalid ones are held or neutral."""
        y = np.asarray(y, dtype=float).reshape(OUT_DIM)
        out: dict[str, FloatArray] = {}
        ok: dict[str, bool] = {}
        for src in self.skill.sources:
            v = np.asarray(raw[src], dtype=float)
            age = float(ages_s.get(src, 0.0)) if ages_s is not None else 0.0
            is_target = src in self._targets
            if valid.get(src, True) and np.all(np.isfinite(v)):
                self._last[src] = ((y + v) if is_target else v.copy(), t_s - age)
                self.age_s[src] = age
                out[src], ok[src] = v, True
                continue
            held = self._last.get(src)
            if held is not None and t_s - held[1] <= self.limit_s[src]:
                self.age_s[src] = t_s - held[1]
                out[src] = held[0] - y if is_target else held[0]
                ok[src] = True
            elif is_target and src in self.priors:
                self.age_s[src] = math.inf
                out[src], ok[src] = self.priors[src] - y, True
            else:
                self.age_s[src] = math.inf
                out[src], ok[src] = np.zeros_like(v), False
        return out, ok
