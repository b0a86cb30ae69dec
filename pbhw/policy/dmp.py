"""Sensor-fed dynamic movement primitives (paper section III-B, eq. 1–2).

y ∈ R³ is the end-effector position in the base frame [m]; the output ÿ [m/s²] is the desired
end-effector acceleration handed to the operational-space controller::

    ÿ = α_z (β_z τ² (y_0 − y) − τ ẏ) + τ² Σ_j φ_j f(x; w_j)                          (1)
    f(x; w_j) = α_z β_z ( x Σ_k ψ_k(x) w_{j,k} / Σ_k ψ_k(x) + w_{j,0} ψ_0(x) )     (2)

with the phase x(t) = exp(−τ t), τ = 0.5 / T for a skill of standard duration T [s], Gaussian
bases ψ_k and the minimum-jerk basis ψ_0. A distance feature (d^f, d^n) is a ``"target"``
feature: a fixed gain moves the attractor from y_0 to the sensed target as ψ_0 goes 0 → 1 (the
goal-relative DMP); the regression and REPS fit the residual. A briefly invalid feature is held
(:class:`FeatureHold`, limits ``Feature.hold_s``) before it turns neutral. The weights are an
array (n_phi, 3, K + 1); REPS sees ``W.ravel()``. The spring is critically damped and the
forcing bounded, so the output is bounded for any finite weights.

The formulation in full, its limits and why: docs/dmp.md.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pbhw.control.trajectory import min_jerk_basis
from pbhw.errors import ConfigError
from pbhw.samples import FloatArray
from pbhw.sensing.blending_state import SIZES, AblationMask, BlendingState

OUT_DIM = 3
"""Output dimension: end-effector position / acceleration in R^3."""

FeatureKind = Literal["const", "state", "goal_error", "target"]

DMP_FORMAT = "pbhw.dmp/1"
"""Format tag of :meth:`DMP.state_dict`."""

ATTRACTOR_GAIN = 1.0
"""Fixed gain κ of a ``"target"`` (distance) feature on ψ_0: the spring's attractor moves from
y_0 by κ × (sensed target − y_0) as ψ_0 goes 0 → 1 (see the module docstring). Not a
parameter: the regression and REPS adjust the residual weights around it."""


@dataclass(frozen=True)
class Feature:
    """One feature vector φ_j of a skill.

    Attributes:
        name: Label, e.g. ``"d_f"``, ``"one"``, ``"b_f_err"``.
        kind: ``"const"`` (the constant 1), ``"state"`` (a state entry as is),
            ``"goal_error"`` (goal minus current value of a state entry, e.g. b_g^f − b_c^f; the
            goal is extracted from demonstrations) or ``"target"`` (a distance entry d = g − y,
            d^f or d^n, turned into the sensed target relative to the primitive's start,
            y + d − y_0 = g − y_0; it carries the fixed attractor gain :data:`ATTRACTOR_GAIN`).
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
                :class:`FeatureHold`).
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


@dataclass
class Demonstration:
    """One demonstration sampled at a fixed period.

    Attributes:
        dt_s: Sample period [s].
        y: End-effector positions [m], (N, 3).
        features: Raw state values recorded alongside, per source entry (N, dim) in its unit.
            A ``<entry>_valid`` key (N,) or (N, 1), 0/1, marks the samples where the entry was
            valid (all valid when absent); invalid samples are held / neutralised exactly as the
            closed loop does (:class:`FeatureHold`).
        yd, ydd: Optional velocities [m/s] and accelerations [m/s²] (N, 3); by finite
            differences of ``y`` when None.
        final_features: Optional raw values (dim,) per entry at the event that ended the
            demonstration (the skill switch; for contact the touch tick, whose force is f_g),
            with ``<entry>_valid`` flags; goals are taken from them where valid.
    """

    dt_s: float
    y: FloatArray
    features: dict[str, FloatArray] = field(default_factory=dict)
    yd: FloatArray | None = None
    ydd: FloatArray | None = None
    final_features: dict[str, FloatArray] | None = None

    def __post_init__(self) -> None:
        self.y = np.asarray(self.y, dtype=float)
        if self.y.ndim != 2 or self.y.shape[1] != OUT_DIM or self.y.shape[0] < 3:
            raise ConfigError("demonstration.y", f"shape {self.y.shape}, expected (N >= 3, 3)")
        if not self.dt_s > 0:
            raise ConfigError("demonstration.dt_s", f"must be > 0, got {self.dt_s}")
        self.features = {k: np.asarray(v, dtype=float) for k, v in self.features.items()}
        for k, v in self.features.items():
            if v.shape[0] != self.y.shape[0]:
                raise ConfigError(f"demonstration.features.{k}", f"{v.shape[0]} samples, y has {self.y.shape[0]}")

    @property
    def t(self) -> FloatArray:
        """Sample times [s] from 0, (N,)."""
        return np.arange(self.y.shape[0], dtype=float) * self.dt_s

    def derivatives(self) -> tuple[FloatArray, FloatArray]:
        """(ẏ, ÿ), each (N, 3): the given ones or second-order finite differences."""
        yd = self.yd if self.yd is not None else np.gradient(self.y, self.dt_s, axis=0, edge_order=2)
        ydd = self.ydd if self.ydd is not None else np.gradient(yd, self.dt_s, axis=0, edge_order=2)
        return np.asarray(yd, dtype=float), np.asarray(ydd, dtype=float)

    @property
    def amplitude_m(self) -> float:
        """max_t ‖y(t) − y(0)‖ [m]."""
        return float(np.max(np.linalg.norm(self.y - self.y[0], axis=1)))

    def valid(self, src: str) -> NDArray[np.bool_]:
        """Validity of entry ``src`` per sample, (N,) bool (all True without a flag)."""
        v = self.features.get(f"{src}_valid")
        if v is None:
            return np.ones(self.y.shape[0], dtype=bool)
        return np.asarray(np.asarray(v).reshape(-1) > 0.5)

    def final_value(self, src: str) -> FloatArray | None:
        """The entry's value at the ending event if recorded and valid there, else its last
        valid sample, else None."""
        ff = self.final_features
        if ff is not None and src in ff and float(np.asarray(ff.get(f"{src}_valid", 1.0)).reshape(-1)[0]) > 0.5:
            return np.asarray(ff[src], dtype=float)
        ok = np.flatnonzero(self.valid(src))
        return np.asarray(self.features[src][ok[-1]], dtype=float) if ok.size else None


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


@dataclass
class DMPState:
    """Integration state: position y [m] (3,), velocity ẏ [m/s] (3,), phase x, attractor y_0 [m] (3,)."""

    y: FloatArray
    yd: FloatArray
    x: float
    y0: FloatArray


PhiSource = Callable[[float, DMPState], ArrayLike]
"""φ at a time [s] since start and the current state, (n_phi,)."""


class DMP:
    """A sensor-fed DMP for one skill (module docstring: equations, bases, goal, layout).

    Args:
        skill: Skill specification (duration, features).
        n_basis: Number K of Gaussian bases.
        alpha_z: Spring gain α_z; β_z = α_z / 4 (critical damping) unless given.
        width: Basis width σ_k as a multiple of the centre spacing in x.
        phi_clip: Scaled features are clipped to ±phi_clip.
        max_dt_s: Largest integration sub-step [s] of :meth:`step`.
        goals: Goal values per goal source in the entry's unit (b_g [px], f_g [N], p_g [px]).
        targets: Prior target position [m] (3,) per target source (d_f, d_n), used until the
            sensor sees the target (:class:`FeatureHold`); extracted from demonstrations.
        attractor_gain: κ of the target features (:data:`ATTRACTOR_GAIN`).
    """

    def __init__(
        self,
        skill: Skill,
        n_basis: int = 10,
        alpha_z: float = 25.0,
        beta_z: float | None = None,
        width: float = 0.8,
        phi_clip: float = 20.0,
        max_dt_s: float = 1e-3,
        goals: Mapping[str, ArrayLike] | None = None,
        targets: Mapping[str, ArrayLike] | None = None,
        attractor_gain: float = ATTRACTOR_GAIN,
    ) -> None:
        if n_basis < 1:
            raise ConfigError("dmp.n_basis", f"must be >= 1, got {n_basis}")
        self.skill = skill
        self.n_basis = int(n_basis)
        self.alpha_z = float(alpha_z)
        self.beta_z = float(beta_z) if beta_z is not None else self.alpha_z / 4.0
        self.phi_clip = float(phi_clip)
        self.width = float(width)
        self.max_dt_s = float(max_dt_s)
        self.tau = skill.tau
        t_k = np.linspace(0.0, skill.duration_s, self.n_basis)
        self.centers = np.exp(-self.tau * t_k)
        spacing = np.abs(np.gradient(self.centers)) if self.n_basis > 1 else np.array([1.0 - math.exp(-0.5)])
        self.widths = 1.0 / (2.0 * (width * spacing) ** 2)
        self.weights = np.zeros((skill.n_phi, OUT_DIM, self.n_basis + 1))
        self.goals: dict[str, FloatArray] = {}
        for src in skill.goal_sources:
            g = np.zeros(SIZES[src]) if goals is None or src not in goals else np.asarray(goals[src], dtype=float)
            self.goals[src] = g.reshape(SIZES[src])
        self.targets: dict[str, FloatArray] = {
            k: np.asarray(v, dtype=float).reshape(OUT_DIM) for k, v in (targets or {}).items()
        }
        self.attractor_gain = float(attractor_gain)
        # Fixed part of the ψ_0 weights: κ on each target component's own output dimension (the
        # scale undoes the feature's scaling, so the term is κ α_z β_z ψ_0 (g − y_0) in metres).
        self.prior_weights = np.zeros_like(self.weights)
        sl = skill.slices()
        for f in skill.features:
            if f.kind == "target":
                i0 = sl[f.name].start
                for d in range(OUT_DIM):
                    self.prior_weights[i0 + d, d, -1] = self.attractor_gain * f.scale
        self.hold = FeatureHold(skill, self.targets)
        self.state = DMPState(np.zeros(OUT_DIM), np.zeros(OUT_DIM), 1.0, np.zeros(OUT_DIM))

    # --- parameters -------------------------------------------------------------------------
    @property
    def n_params(self) -> int:
        """Length of the flat parameter vector: n_phi · 3 · (K + 1)."""
        return int(self.weights.size)

    def get_params(self) -> FloatArray:
        """Weights as a flat vector (copy), ``W.ravel()`` of W (n_phi, 3, K + 1)."""
        return self.weights.ravel().copy()

    def set_params(self, theta: ArrayLike) -> None:
        """Set the weights from a flat vector of length :attr:`n_params`."""
        theta = np.asarray(theta, dtype=float)
        if theta.shape != (self.n_params,):
            raise ConfigError("dmp.params", f"shape {theta.shape}, expected ({self.n_params},)")
        if not np.all(np.isfinite(theta)):
            raise ConfigError("dmp.params", "non-finite values")
        self.weights = theta.reshape(self.weights.shape).copy()

    @property
    def effective_weights(self) -> FloatArray:
        """Weights acting in eq. 2: the parameters plus the fixed attractor gains, (n_phi, 3, K + 1)."""
        return np.asarray(self.weights + self.prior_weights)

    # --- persistence ------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Everything that defines this DMP as plain values and float64 tensors (the skill by
        name, constructor parameters, goals, target priors, weights), loadable with
        ``torch.load(weights_only=True)``; :meth:`from_state_dict` rebuilds it."""
        import torch

        return {
            "format": DMP_FORMAT,
            "skill": self.skill.name,
            "n_basis": self.n_basis,
            "alpha_z": self.alpha_z,
            "beta_z": self.beta_z,
            "width": self.width,
            "phi_clip": self.phi_clip,
            "max_dt_s": self.max_dt_s,
            "attractor_gain": self.attractor_gain,
            "goals": {k: torch.from_numpy(np.asarray(v, dtype=np.float64).copy()) for k, v in self.goals.items()},
            "targets": {k: torch.from_numpy(np.asarray(v, dtype=np.float64).copy()) for k, v in self.targets.items()},
            "weights": torch.from_numpy(self.weights.copy()),
        }

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Any], where: str = "dmp") -> DMP:
        """Inverse of :meth:`state_dict`; ConfigError naming ``where`` and the field if malformed."""
        if state.get("format") != DMP_FORMAT:
            raise ConfigError(f"{where}.format", f"expected {DMP_FORMAT!r}, got {state.get('format')!r}")
        name = state.get("skill")
        if name not in SKILLS:
            raise ConfigError(f"{where}.skill", f"unknown skill {name!r}; valid: {sorted(SKILLS)}")
        dmp = cls(
            SKILLS[str(name)],
            n_basis=int(state["n_basis"]),
            alpha_z=float(state["alpha_z"]),
            beta_z=float(state["beta_z"]),
            width=float(state["width"]),
            phi_clip=float(state["phi_clip"]),
            max_dt_s=float(state["max_dt_s"]),
            goals={k: np.asarray(v, dtype=float) for k, v in dict(state["goals"]).items()},
            targets={k: np.asarray(v, dtype=float) for k, v in dict(state["targets"]).items()},
            attractor_gain=float(state["attractor_gain"]),
        )
        w = np.asarray(state["weights"], dtype=float)
        if w.shape != dmp.weights.shape:
            raise ConfigError(f"{where}.weights", f"shape {w.shape}, expected {dmp.weights.shape} for {name}")
        dmp.weights = w.copy()
        return dmp

    def copy(self) -> DMP:
        """An independent DMP with the same parameters, reset (phase 1, at rest at the origin)."""
        return DMP.from_state_dict(self.state_dict())

    # --- bases ------------------------------------------------------------------------------
    def phase(self, t_s: ArrayLike) -> FloatArray:
        """x(t) = exp(−τ t) for times [s] since the start."""
        return np.asarray(np.exp(-self.tau * np.asarray(t_s, dtype=float)), dtype=float)

    def basis(self, x: ArrayLike) -> FloatArray:
        """The K + 1 basis values multiplying the weights of one feature row, (..., K + 1):
        α_z β_z [x ψ_k(x) / Σ_k ψ_k(x) for k = 1..K, ψ_0(x)]."""
        x = np.asarray(x, dtype=float)
        xe = x[..., None]
        psi = np.exp(-self.widths * (xe - self.centers) ** 2)
        rbf = xe * psi / np.maximum(psi.sum(axis=-1, keepdims=True), 1e-300)
        s = -np.log(np.maximum(x, 1e-300)) / (self.tau * self.skill.duration_s)
        return np.asarray(self.alpha_z * self.beta_z * np.concatenate([rbf, min_jerk_basis(s)[..., None]], axis=-1))

    def _clip(self, phi: ArrayLike) -> FloatArray:
        phi = np.asarray(phi, dtype=float)
        if phi.shape[-1] != self.skill.n_phi:
            raise ConfigError("dmp.phi", f"shape {phi.shape}, expected (..., {self.skill.n_phi})")
        return np.clip(phi, -self.phi_clip, self.phi_clip)

    def forcing_terms(self, x: float, phi: ArrayLike) -> dict[str, FloatArray]:
        """Per feature j, its forcing contribution φ_j f(x; w_j), (3,) each (before τ²)."""
        b = self.basis(x)
        phi = self._clip(phi)
        return {
            name: np.einsum("i,idk,k->d", phi[sl], self.effective_weights[sl], b)
            for name, sl in self.skill.slices().items()
        }

    def forcing(self, x: float, phi: ArrayLike) -> FloatArray:
        """Σ_j φ_j f(x; w_j), (3,) [m · (1/τ²) / s²]; ÿ gets τ² times this."""
        phi = self._clip(phi)
        w = phi @ self.effective_weights.reshape(self.skill.n_phi, -1)
        return np.asarray(w.reshape(OUT_DIM, self.n_basis + 1) @ self.basis(x))

    def goal(self, phi_final: ArrayLike, y0: ArrayLike | None = None) -> FloatArray:
        """Rest point y_∞ = y_0 + Σ_i φ_i W[i, :, K] [m] (3,) for features held at ``phi_final``
        (W the effective weights: with a target feature, y_∞ = g + the learnt offset)."""
        y0 = self.state.y0 if y0 is None else np.asarray(y0, dtype=float)
        return np.asarray(y0 + np.einsum("i,id->d", self._clip(phi_final), self.effective_weights[:, :, -1]))

    # --- features ---------------------------------------------------------------------------
    def phi(
        self,
        raw: Mapping[str, ArrayLike],
        valid: Mapping[str, bool] | None = None,
        y: ArrayLike | None = None,
        y0: ArrayLike | None = None,
    ) -> FloatArray:
        """φ from raw state values with this DMP's goals (see :meth:`Skill.phi`); y defaults to
        the DMP's position, y0 to its attractor."""
        y = self.state.y if y is None else y
        y0 = self.state.y0 if y0 is None else y0
        return self.skill.phi(raw, self.goals, valid, y, y0)

    def phi_from_state(self, state: BlendingState, mask: AblationMask | None = None) -> FloatArray:
        """φ (n_phi,) from the blending state. A briefly invalid entry is held at its last valid
        value (:class:`FeatureHold`, ages in ``self.hold.age_s``); one invalid for longer than
        its hold limit, or masked out, gives a zero feature. y is the state's ``p_ee_m`` (the
        position d was computed with), else the DMP's."""
        mask = mask or AblationMask()
        srcs = [s for s in self.skill.sources if s in mask.enabled]
        y = self.state.y if state.p_ee_m is None else np.asarray(state.p_ee_m, dtype=float)
        raw, valid = self.hold.update(
            state.time_s,
            {s: state[s].value for s in srcs},
            {s: state[s].valid for s in srcs},
            y,
            {s: state[s].age_s for s in srcs},
        ) if srcs else ({}, {})  # fmt: skip
        for s in self.skill.sources:
            if s not in mask.enabled:
                raw[s], valid[s] = np.zeros(SIZES[s]), False
        return self.phi(raw, valid, y, self.state.y0)

    def demo_phi(self, demo: Demonstration, y0: ArrayLike | None = None) -> FloatArray:
        """φ (N, n_phi) along a demonstration as the closed loop would see it: its validity
        flags applied with a fresh :class:`FeatureHold` (same limits and priors), y_0 = y(0)."""
        hold = FeatureHold(self.skill, self.targets)
        y0 = demo.y[0] if y0 is None else np.asarray(y0, dtype=float)
        valid = {s: demo.valid(s) for s in self.skill.sources}
        out = np.empty((demo.y.shape[0], self.skill.n_phi))
        for n, t in enumerate(demo.t):
            raw, ok = hold.update(
                float(t), {s: demo.features[s][n] for s in self.skill.sources},
                {s: bool(valid[s][n]) for s in self.skill.sources}, demo.y[n],
            )  # fmt: skip
            out[n] = self.skill.phi(raw, self.goals, ok, demo.y[n], y0)
        return out

    # --- integration ------------------------------------------------------------------------
    def reset(self, y0: ArrayLike, yd: ArrayLike | None = None, x: float = 1.0, y: ArrayLike | None = None) -> None:
        """Restart: attractor y_0 [m] (3,), position y [m] (default y_0), velocity [m/s] (default 0),
        phase x (default 1; eq. 6–7 blend it)."""
        y0 = np.asarray(y0, dtype=float).reshape(OUT_DIM).copy()
        self.hold.clear()
        self.state = DMPState(
            y=y0.copy() if y is None else np.asarray(y, dtype=float).reshape(OUT_DIM).copy(),
            yd=np.zeros(OUT_DIM) if yd is None else np.asarray(yd, dtype=float).reshape(OUT_DIM).copy(),
            x=float(x),
            y0=y0,
        )

    def acceleration(
        self,
        phi: ArrayLike,
        y: ArrayLike | None = None,
        yd: ArrayLike | None = None,
        x: float | None = None,
    ) -> FloatArray:
        """Eq. 1: desired acceleration ÿ [m/s²] (3,) at (y, ẏ, x), by default the DMP's state."""
        st = self.state
        y = st.y if y is None else np.asarray(y, dtype=float)
        yd = st.yd if yd is None else np.asarray(yd, dtype=float)
        x = st.x if x is None else float(x)
        t2 = self.tau**2
        spring = self.alpha_z * (self.beta_z * t2 * (st.y0 - y) - self.tau * yd)
        return np.asarray(spring + t2 * self.forcing(x, phi))

    def step(self, dt_s: float, phi: ArrayLike | PhiSource, t_s: float = 0.0) -> FloatArray:
        """Advance the state by dt_s [s] (sub-steps of at most ``max_dt_s``, semi-implicit Euler,
        phase exact) with φ given (n_phi,) or as a callable of (time, state). Returns the
        acceleration [m/s²] (3,) at the start of the step."""
        n = max(1, math.ceil(dt_s / self.max_dt_s - 1e-9))
        h = dt_s / n
        decay = math.exp(-self.tau * h)
        first: FloatArray | None = None
        st = self.state
        for i in range(n):
            p = phi(t_s + i * h, st) if callable(phi) else phi
            acc = self.acceleration(p)
            if first is None:
                first = acc
            st.yd = st.yd + h * acc
            st.y = st.y + h * st.yd
            st.x *= decay
        assert first is not None
        return first

    def integrate(
        self,
        phi: ArrayLike | PhiSource,
        duration_s: float,
        dt_s: float,
        y0: ArrayLike | None = None,
        yd0: ArrayLike | None = None,
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Roll out from ``y0`` (default: current state) for ``duration_s`` [s] at period ``dt_s``.

        Args:
            phi: Constant φ (n_phi,), a recorded sequence (N, n_phi) (held at its last row past
                its end), or a callable of (time [s], state) (e.g. features computed from y).

        Returns:
            (t [s] (N,), y [m] (N, 3), ydd [m/s²] (N, 3)) with N = round(duration / dt) + 1;
            row i is the state at t_i (ydd the acceleration commanded from it).
        """
        if y0 is not None:
            self.reset(y0, yd0)
        n = round(duration_s / dt_s) + 1
        ts = np.arange(n, dtype=float) * dt_s
        source: ArrayLike | PhiSource
        if callable(phi):
            source = phi
        else:
            arr = np.asarray(phi, dtype=float)
            if arr.ndim == 1:
                source = arr
            else:
                # A recorded sequence, sampled at dt_s: linear interpolation between samples
                # for the sub-steps, held at the last one past its end.
                t_rec = np.arange(len(arr)) * dt_s

                def source(t: float, _st: DMPState) -> FloatArray:
                    i = int(np.clip(np.searchsorted(t_rec, t, side="right") - 1, 0, len(arr) - 1))
                    if i + 1 >= len(arr):
                        return np.asarray(arr[-1])
                    a = (t - t_rec[i]) / dt_s
                    return np.asarray((1.0 - a) * arr[i] + a * arr[i + 1])

        ys = np.empty((n, OUT_DIM))
        accs = np.empty((n, OUT_DIM))
        for i in range(n):
            ys[i] = self.state.y
            accs[i] = self.step(dt_s, source, ts[i])
        return ts, ys, accs

    # --- regression -------------------------------------------------------------------------
    @classmethod
    def fit(
        cls,
        skill: Skill,
        demos: Sequence[Demonstration],
        ridge: float = 1e-8,
        goals: Mapping[str, ArrayLike] | None = None,
        hold_T: float = 3.0,
        targets: Mapping[str, ArrayLike] | None = None,
        target_cross_terms: bool = True,
        feature_ridge: Mapping[str, float] | None = None,
        **kwargs: float,
    ) -> DMP:
        """Weights by ridge linear regression of eq. 1–2 over all demonstrations.

        Goals (b_g, f_g, p_g) and target priors are extracted from the demonstrations
        (:func:`extract_goals`) unless given. Per demonstration y_0 = y(0), x(t) = exp(−τ t)
        and φ as the closed loop sees it (:meth:`demo_phi`). The regression target is the residual
        (ÿ − α_z(β_z τ²(y_0 − y) − τ ẏ)) / τ² − (fixed attractor-gain term), the regressors
        φ_i(t) · basis(x(t)) (without the other axes' target components, ``target_cross_terms``),
        solved over all samples of all demonstrations with a Tikhonov term ``ridge`` ×
        mean(diag AᵀA).

        Args:
            skill: The skill.
            demos: Demonstrations with every source entry of the skill in ``features``.
            ridge: Relative ridge coefficient.
            goals: Override the extracted goals.
            hold_T: Demonstrations are taken to end at rest: each is extended by holding its
                last position and features for hold_T × T (velocity and acceleration zero), so
                that the x-weighted part of the forcing is fitted to vanish and the rest point
                (x → 0) is the demonstration's end point. 0 disables.
            targets: Override the target priors.
            target_cross_terms: Fit weights from each target component to every output axis
                (default). False: component i drives output axis i only. On the open_cap
                demonstrations False generalises better open loop but worse in closed loop, so
                the couplings are kept (figures: docs/experiments.md).
            feature_ridge: Multiplier of ``ridge`` per feature name (default 1 for every
                feature), e.g. ``{"b_f_err": 100}``: the image-box feedback then carries only
                what the target feature cannot.
            **kwargs: Passed to the constructor (n_basis, alpha_z, width, ...).
        """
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
        found_goals, found_targets = extract_goals(skill, demos)
        goals = found_goals if goals is None else goals
        targets = found_targets if targets is None else targets
        dmp = cls(skill, goals=goals, targets=targets, **kwargs)  # type: ignore[arg-type]
        rows, targets_f = [], []
        t2 = dmp.tau**2
        for d in demos:
            yd, ydd = d.derivatives()
            y = d.y
            phi = dmp._clip(dmp.demo_phi(d))
            nh = round(hold_T * skill.duration_s / d.dt_s) if hold_T > 0 else 0
            if nh:
                y = np.concatenate([y, np.repeat(y[-1:], nh, axis=0)])
                yd = np.concatenate([yd, np.zeros((nh, OUT_DIM))])
                ydd = np.concatenate([ydd, np.zeros((nh, OUT_DIM))])
                phi = np.concatenate([phi, np.repeat(phi[-1:], nh, axis=0)])
            x = dmp.phase(np.arange(len(y), dtype=float) * d.dt_s)
            basis = dmp.basis(x)
            fixed = np.einsum("ni,idk,nk->nd", phi, dmp.prior_weights, basis)
            f_target = (ydd - dmp.alpha_z * (dmp.beta_z * t2 * (y[0] - y) - dmp.tau * yd)) / t2 - fixed
            rows.append((phi[:, :, None] * basis[:, None, :]).reshape(len(x), -1))
            targets_f.append(f_target)
        A = np.concatenate(rows)
        B = np.concatenate(targets_f)
        AtA = A.T @ A
        nk = dmp.n_basis + 1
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
        dmp.weights = W.reshape(skill.n_phi, nk, OUT_DIM).transpose(0, 2, 1).copy()
        return dmp
