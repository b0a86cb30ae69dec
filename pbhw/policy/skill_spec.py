"""Skill specifications (paper section III-B): a primitive's name, standard duration T [s] and
feature vectors φ_j (:class:`Feature`: a constant, a state entry, a goal error or a sensed
target), with their default scales and hold limits, and the paper's skills (:data:`SKILLS`).
The DMP that runs a skill: :mod:`pbhw.policy.dmp`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from pbhw.errors import ConfigError
from pbhw.samples import FloatArray
from pbhw.sensing.blending_state import SIZES

OUT_DIM = 3
"""Output dimension: end-effector position / acceleration in R^3."""

FeatureKind = Literal["const", "state", "goal_error", "target"]


@dataclass(frozen=True)
class Feature:
    """One feature vector φ_j of a skill.

    Attributes:
        name: Label, e.g. ``"d_f"``, ``"one"``, ``"b_f_err"``.
        kind: ``"const"`` (the constant 1), ``"state"`` (a state entry as is),
            ``"goal_error"`` (goal minus current value of a state entry, e.g. b_g^f − b_c^f; the
            goal is extracted from demonstrations) or ``"target"`` (a distance entry d = g − y,
            d^f or d^n, turned into the sensed target relative to the primitive's start,
            y + d − y_0 = g − y_0; it carries the fixed attractor gain :data:`pbhw.policy.dmp.ATTRACTOR_GAIN`).
        source: The :mod:`pbhw.sensing.blending_state` entry it is read from (``"d_f"``, ``"b_f"``,
            ``"f_c"``, ``"p_c"``, ...); None for ``"const"``.
        dim: Number of components.
        scale: Divides the raw value (in the entry's unit: m, px, N) to a dimensionless one.
        hold_s: While the entry is invalid, its last valid value is held for up to this age [s]
            (the entry's age when it was seen plus the time since); older, the feature is
            neutral (zero). A target is held as the sensed target position in the base frame
            (valid for a static object however the arm moves), so by default indefinitely.
    """

    name: str
    kind: FeatureKind
    source: str | None
    dim: int
    scale: float = 1.0
    hold_s: float = 0.0

    def __post_init__(self) -> None:
        if self.kind == "const":
            if self.source is not None or self.dim != 1:
                raise ConfigError(f"feature.{self.name}", "a const feature has no source and dim 1")
        elif self.source not in SIZES:
            raise ConfigError(f"feature.{self.name}", f"source {self.source!r} not in {sorted(SIZES)}")
        elif SIZES[self.source] != self.dim:
            raise ConfigError(f"feature.{self.name}", f"dim {self.dim} != size {SIZES[self.source]} of {self.source}")
        if not self.scale > 0:
            raise ConfigError(f"feature.{self.name}", f"scale must be > 0, got {self.scale}")
        if self.kind == "target" and self.dim != OUT_DIM:
            raise ConfigError(f"feature.{self.name}", f"a target feature has dim {OUT_DIM}")
        if not self.hold_s >= 0:
            raise ConfigError(f"feature.{self.name}", f"hold_s must be >= 0, got {self.hold_s}")


# Default scales: distances in 0.1 m, image coordinates in 100 px, forces in 10 N.
D_SCALE_M = 0.1
PX_SCALE = 100.0
F_SCALE_N = 10.0

ONE = Feature("one", "const", None, 1)


# Hold limits of briefly invalid entries [s]: image boxes a few frames, forces one sample,
# contact points a few samples; targets (positions in the base frame) indefinitely.
HOLD_S = {"b_f": 0.5, "b_n": 0.5, "f_c": 0.05, "p_c": 0.2}


def _target(src: str) -> Feature:
    return Feature(src, "target", src, SIZES[src], D_SCALE_M, math.inf)


def _err(src: str, scale: float) -> Feature:
    return Feature(f"{src}_err", "goal_error", src, SIZES[src], scale, HOLD_S.get(src, 0.0))


@dataclass(frozen=True)
class Skill:
    """A primitive's specification: name, standard duration T [s] and feature vectors φ."""

    name: str
    duration_s: float
    features: tuple[Feature, ...]

    def __post_init__(self) -> None:
        if not self.duration_s > 0:
            raise ConfigError(f"skill.{self.name}.duration_s", f"must be > 0, got {self.duration_s}")
        if not self.features:
            raise ConfigError(f"skill.{self.name}.features", "at least one feature")

    @property
    def tau(self) -> float:
        """Time constant τ = 0.5 / T [1/s]."""
        return 0.5 / self.duration_s

    @property
    def n_phi(self) -> int:
        """Total number of scalar feature components."""
        return sum(f.dim for f in self.features)

    @property
    def target_sources(self) -> tuple[str, ...]:
        """Distance entries used as targets (d^f, d^n)."""
        return tuple(f.source for f in self.features if f.kind == "target" and f.source is not None)

    @property
    def goal_sources(self) -> tuple[str, ...]:
        """State entries whose goal values are extracted from demonstrations (b_g, f_g, p_g)."""
        return tuple(f.source for f in self.features if f.kind == "goal_error" and f.source is not None)

    @property
    def sources(self) -> tuple[str, ...]:
        """State entries the features read."""
        return tuple(dict.fromkeys(f.source for f in self.features if f.source is not None))

    def slices(self) -> dict[str, slice]:
        """Where each feature's components lie in φ."""
        out, i = {}, 0
        for f in self.features:
            out[f.name] = slice(i, i + f.dim)
            i += f.dim
        return out

    def phi(
        self,
        raw: Mapping[str, ArrayLike],
        goals: Mapping[str, ArrayLike],
        valid: Mapping[str, bool] | None = None,
        y: ArrayLike | None = None,
        y0: ArrayLike | None = None,
    ) -> FloatArray:
        """Scaled feature vector φ (n_phi,) from raw state values.

        Args:
            raw: Value per source entry, in its unit (d [m] (3,), b [px] (4,), f [N] (3,),
                p [px] (2,)). Entries may also carry a leading time axis (N, dim); then φ is
                (N, n_phi).
            goals: Goal value per goal source (same units).
            valid: Optional validity per source; an invalid (or masked) source gives a zero
                feature, i.e. no forcing from that term (holding is the caller's:
                :class:`pbhw.policy.feature_hold.FeatureHold`).
            y, y0: End-effector position [m] (3,) or (N, 3) and the primitive's start y_0 [m]
                (3,); needed by target features, whose value is y + d − y_0.
        """
        parts: list[FloatArray] = []
        lead: tuple[int, ...] | None = None
        for f in self.features:
            if f.source is None:
                continue
            lead = np.asarray(raw[f.source], dtype=float).shape[:-1]
            break
        lead = lead or ()
        for f in self.features:
            if f.kind == "const":
                parts.append(np.ones((*lead, 1)))
                continue
            assert f.source is not None
            v = np.asarray(raw[f.source], dtype=float)
            if v.shape != (*lead, f.dim):
                raise ConfigError(f"phi.{f.source}", f"shape {v.shape}, expected {(*lead, f.dim)}")
            if f.kind == "goal_error":
                v = np.asarray(goals[f.source], dtype=float) - v
            elif f.kind == "target":
                if y is None or y0 is None:
                    raise ConfigError(f"phi.{f.source}", "a target feature needs y and y0")
                v = v + np.asarray(y, dtype=float) - np.asarray(y0, dtype=float)
            if valid is not None and not valid.get(f.source, True):
                v = np.zeros_like(v)
            parts.append(v / f.scale)
        return np.concatenate(parts, axis=-1)


# The paper's skills. Durations are the defaults of the sim tasks. The breaker's press also has
# d^n as a target feature (the paper lists [1, p_g − p_c] for every final skill): its reward
# sensor reads only off / on and its contact point says nothing of the depth, so without d^n
# the press is a displacement from where it starts, while the rocker latches only in a narrow
# band of depths and a hand-over before the touch leaves the finger 1.2–2.1 cm above it. With
# d^n the press ends at a depth below the sensed rocker (the demonstrated one, then REPS's).
REACH = Skill("reach", 2.0, (_target("d_f"), ONE, _err("b_f", PX_SCALE)))
ADJUST = Skill("adjust", 1.5, (_target("d_n"), ONE, _err("b_n", PX_SCALE)))
CONTACT = Skill("contact", 1.0, (ONE, _err("f_c", F_SCALE_N)))
OPEN_CAP = Skill("open_cap", 2.0, (ONE, _err("p_c", PX_SCALE)))
TURN_DIAL = Skill("turn_dial", 2.0, (ONE, _err("p_c", PX_SCALE)))
TURN_BREAKER = Skill("turn_breaker", 1.0, (_target("d_n"), ONE, _err("p_c", PX_SCALE)))
SKILLS: dict[str, Skill] = {s.name: s for s in (REACH, ADJUST, CONTACT, OPEN_CAP, TURN_DIAL, TURN_BREAKER)}
