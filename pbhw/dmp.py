"""Sensor-fed dynamic movement primitives (paper section III-B, eq. 1–2).

Transformation system (per output dimension, y ∈ R^3 the end-effector position in the base
frame [m], output ÿ the desired end-effector acceleration [m/s²] handed to the operational-space
controller)::

    ÿ = α_z (β_z τ² (y_0 − y) − τ ẏ) + τ² Σ_j φ_j f(x; w_j)                          (1)

    f(x; w_j) = α_z β_z ( x Σ_k ψ_k(x) w_{j,k} / Σ_k ψ_k(x) + w_{j,0} ψ_0(x) )     (2)

Canonical system ẋ = −τ x, x(0) = 1, so x(t) = exp(−τ t), with τ = 0.5 / T for a skill of
standard duration T [s] (so x(T) = e^-0.5 ≈ 0.61, x(3T) ≈ 0.22).

Bases.
    ψ_k(x) = exp(−h_k (x − c_k)²), k = 1..K: centres c_k = exp(−τ t_k) with t_k spaced evenly
    in time over [0, T]; widths h_k = 1 / (2 σ_k²) with σ_k = ``width`` × (spacing of the
    centres in x around c_k). ψ_0 is the minimum-jerk curve from 0 to 1 over the standard
    duration, written in the phase: with s(x) = clip(−ln(x) / (τ T), 0, 1) = clip(t / T, 0, 1),
    ψ_0(x) = 10 s³ − 15 s⁴ + 6 s⁵; it is 0 at x = 1 and 1 for x ≤ e^-0.5 (t ≥ T).

Attractor and goal. As in the paper, y_0 is the spring's attractor: it is the start position of
the primitive (reset to the current position when a primitive takes over, eq. 6–7) and with all
weights zero the DMP rests at y_0. The motion is carried by the forcing term: the x-weighted
Gaussian part vanishes as x → 0 while ψ_0 → 1, so for features that settle to φ(∞) the DMP
converges to (see :meth:`DMP.goal`)::

    y_∞ = y_0 + Σ_j φ_j(∞) ⊙ w_{j,0}          (per output dimension d: Σ_i φ_i(∞) W[i, d, K])

Regression from demonstrations sets the w_{j,0} so that y_∞ is the demonstrations' end point;
for sensor features that depend on the motion (d^f = g_obj − p_ee, ...) the goal follows the
sensed object.

Features onto the 3-D output. φ is the concatenation of the skill's feature vectors (each
component scaled by the feature's ``scale`` into a dimensionless number of order 1 and clipped
to ±``phi_clip``). Every scalar feature component i has its own weight row for every output
dimension d: ``W[i, d, :]`` holds (w_{i,d,1..K}, w_{i,d,0}), so the weights are an array of shape
(n_phi, 3, K + 1) — e.g. reach, φ = [d^f (3), 1, b_g^f − b_c^f (4)], n_phi = 8, K = 10: 264
parameters. The flat parameter vector for REPS is ``W.ravel()`` (C order).

Limits of the formulation (measured with synthetic reaches, see tests/test_dmp.py). Because
y_0 is the attractor, the end-point offset y_end − y_0 must be carried by the features at the end
of the motion. Where demonstrations differ in it while their final features agree (different
start poses, ±2 cm: ~3 % RMSE; surface depth varying under a force-terminated press: >10 %), one
weight set cannot reproduce them open loop. Regressed weights also do not guarantee a good
closed loop when the features are fed back from the motion (d^f = g − y): ridge regression may
pick negative gains on d^f, so the motion stays bounded (below) but can leave the demonstrated
path; REPS, which these weights initialise, optimises the closed loop.

Stability. The spring is critically damped (β_z = α_z / 4) and the forcing is bounded (bounded
bases, bounded weights, clipped features), so the output stays bounded for any finite weights,
also when the features are fed back from the state (e.g. d^f computed from y).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from pbhw.blending_state import SIZES, AblationMask, BlendingState
from pbhw.errors import ConfigError
from pbhw.samples import FloatArray

OUT_DIM = 3
"""Output dimension: end-effector position / acceleration in R^3."""

FeatureKind = Literal["const", "state", "goal_error"]


@dataclass(frozen=True)
class Feature:
    """One feature vector φ_j of a skill.

    Attributes:
        name: Label, e.g. ``"d_f"``, ``"one"``, ``"b_f_err"``.
        kind: ``"const"`` (the constant 1), ``"state"`` (a state entry as is, e.g. d^f) or
            ``"goal_error"`` (goal minus current value of a state entry, e.g. b_g^f − b_c^f; the
            goal is extracted from demonstrations).
        source: The :mod:`pbhw.blending_state` entry it is read from (``"d_f"``, ``"b_f"``,
            ``"f_c"``, ``"p_c"``, ...); None for ``"const"``.
        dim: Number of components.
        scale: Divides the raw value (in the entry's unit: m, px, N) to a dimensionless one.
    """

    name: str
    kind: FeatureKind
    source: str | None
    dim: int
    scale: float = 1.0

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


# Default scales: distances in 0.1 m, image coordinates in 100 px, forces in 10 N.
D_SCALE_M = 0.1
PX_SCALE = 100.0
F_SCALE_N = 10.0

ONE = Feature("one", "const", None, 1)


def _dist(src: str) -> Feature:
    return Feature(src, "state", src, SIZES[src], D_SCALE_M)


def _err(src: str, scale: float) -> Feature:
    return Feature(f"{src}_err", "goal_error", src, SIZES[src], scale)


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
    def goal_sources(self) -> tuple[str, ...]:
        """State entries whose goal values are extracted from demonstrations."""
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
    ) -> FloatArray:
        """Scaled feature vector φ (n_phi,) from raw state values.

        Args:
            raw: Value per source entry, in its unit (d [m] (3,), b [px] (4,), f [N] (3,),
                p [px] (2,)). Entries may also carry a leading time axis (N, dim); then φ is
                (N, n_phi).
            goals: Goal value per goal source (same units).
            valid: Optional validity per source; an invalid (or masked) source gives a zero
                feature, i.e. no forcing from that term.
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
            if valid is not None and not valid.get(f.source, True):
                v = np.zeros_like(v)
            parts.append(v / f.scale)
        return np.concatenate(parts, axis=-1)


# The paper's skills. Durations are the defaults of the sim tasks.
REACH = Skill("reach", 2.0, (_dist("d_f"), ONE, _err("b_f", PX_SCALE)))
ADJUST = Skill("adjust", 1.5, (_dist("d_n"), ONE, _err("b_n", PX_SCALE)))
CONTACT = Skill("contact", 1.0, (ONE, _err("f_c", F_SCALE_N)))
OPEN_CAP = Skill("open_cap", 2.0, (ONE, _err("p_c", PX_SCALE)))
TURN_DIAL = Skill("turn_dial", 2.0, (ONE, _err("p_c", PX_SCALE)))
TURN_BREAKER = Skill("turn_breaker", 1.0, (ONE, _err("p_c", PX_SCALE)))
SKILLS: dict[str, Skill] = {s.name: s for s in (REACH, ADJUST, CONTACT, OPEN_CAP, TURN_DIAL, TURN_BREAKER)}


def min_jerk(s: ArrayLike) -> FloatArray:
    """Minimum-jerk profile 10 s³ − 15 s⁴ + 6 s⁵ of s clipped to [0, 1]."""
    u: FloatArray = np.clip(np.asarray(s, dtype=float), 0.0, 1.0)
    return np.asarray(u**3 * (10.0 - 15.0 * u + 6.0 * u**2), dtype=float)


@dataclass
class Demonstration:
    """One demonstration sampled at a fixed period.

    Attributes:
        dt_s: Sample period [s].
        y: End-effector positions [m], (N, 3).
        features: Raw state values recorded alongside, per source entry (N, dim) in its unit.
        yd, ydd: Optional velocities [m/s] and accelerations [m/s²] (N, 3); by finite
            differences of ``y`` when None.
    """

    dt_s: float
    y: FloatArray
    features: dict[str, FloatArray] = field(default_factory=dict)
    yd: FloatArray | None = None
    ydd: FloatArray | None = None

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
    ) -> None:
        if n_basis < 1:
            raise ConfigError("dmp.n_basis", f"must be >= 1, got {n_basis}")
        self.skill = skill
        self.n_basis = int(n_basis)
        self.alpha_z = float(alpha_z)
        self.beta_z = float(beta_z) if beta_z is not None else self.alpha_z / 4.0
        self.phi_clip = float(phi_clip)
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
        return np.asarray(self.alpha_z * self.beta_z * np.concatenate([rbf, min_jerk(s)[..., None]], axis=-1))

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
            name: np.einsum("i,idk,k->d", phi[sl], self.weights[sl], b)
            for name, sl in self.skill.slices().items()
        }

    def forcing(self, x: float, phi: ArrayLike) -> FloatArray:
        """Σ_j φ_j f(x; w_j), (3,) [m · (1/τ²) / s²]; ÿ gets τ² times this."""
        phi = self._clip(phi)
        w = phi @ self.weights.reshape(self.skill.n_phi, -1)
        return np.asarray(w.reshape(OUT_DIM, self.n_basis + 1) @ self.basis(x))

    def goal(self, phi_final: ArrayLike, y0: ArrayLike | None = None) -> FloatArray:
        """Rest point y_∞ = y_0 + Σ_i φ_i W[i, :, K] [m] (3,) for features held at ``phi_final``."""
        y0 = self.state.y0 if y0 is None else np.asarray(y0, dtype=float)
        return np.asarray(y0 + np.einsum("i,id->d", self._clip(phi_final), self.weights[:, :, -1]))

    # --- features ---------------------------------------------------------------------------
    def phi(self, raw: Mapping[str, ArrayLike], valid: Mapping[str, bool] | None = None) -> FloatArray:
        """φ from raw state values with this DMP's goals (see :meth:`Skill.phi`)."""
        return self.skill.phi(raw, self.goals, valid)

    def phi_from_state(self, state: BlendingState, mask: AblationMask | None = None) -> FloatArray:
        """φ (n_phi,) from the blending state; invalid or masked-out entries give zero features."""
        mask = mask or AblationMask()
        raw = {src: state[src].value for src in self.skill.sources}
        valid = {src: state[src].valid and src in mask.enabled for src in self.skill.sources}
        return self.phi(raw, valid)

    # --- integration ------------------------------------------------------------------------
    def reset(self, y0: ArrayLike, yd: ArrayLike | None = None, x: float = 1.0, y: ArrayLike | None = None) -> None:
        """Restart: attractor y_0 [m] (3,), position y [m] (default y_0), velocity [m/s] (default 0),
        phase x (default 1; eq. 6–7 blend it)."""
        y0 = np.asarray(y0, dtype=float).reshape(OUT_DIM).copy()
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
        **kwargs: float,
    ) -> DMP:
        """Weights by ridge linear regression of eq. 1–2 over all demonstrations.

        Goals (b_g, f_g, p_g) are the mean over demonstrations of the final recorded values
        unless given. Per demonstration y_0 = y(0) and x(t) = exp(−τ t); the regression target
        is (ÿ − α_z(β_z τ²(y_0 − y) − τ ẏ)) / τ², the regressors φ_i(t) · basis(x(t)), the same
        for every output dimension, solved jointly over all samples of all demonstrations with
        a Tikhonov term ``ridge`` × mean(diag AᵀA).

        Args:
            skill: The skill.
            demos: Demonstrations with every source entry of the skill in ``features``.
            ridge: Relative ridge coefficient.
            goals: Override the extracted goals.
            hold_T: Demonstrations are taken to end at rest: each is extended by holding its
                last position and features for hold_T × T (velocity and acceleration zero), so
                that the x-weighted part of the forcing is fitted to vanish and the rest point
                (x → 0) is the demonstration's end point. 0 disables.
            **kwargs: Passed to the constructor (n_basis, alpha_z, width, ...).
        """
        if not demos:
            raise ConfigError("dmp.fit", "no demonstrations")
        for i, d in enumerate(demos):
            missing = [s for s in skill.sources if s not in d.features]
            if missing:
                raise ConfigError(f"dmp.fit.demos[{i}]", f"missing features {missing}")
        if goals is None:
            goals = {s: np.mean([d.features[s][-1] for d in demos], axis=0) for s in skill.goal_sources}
        dmp = cls(skill, goals=goals, **kwargs)  # type: ignore[arg-type]
        rows, targets = [], []
        for d in demos:
            yd, ydd = d.derivatives()
            y, feats, t = d.y, d.features, d.t
            nh = round(hold_T * skill.duration_s / d.dt_s) if hold_T > 0 else 0
            if nh:
                y = np.concatenate([y, np.repeat(y[-1:], nh, axis=0)])
                yd = np.concatenate([yd, np.zeros((nh, OUT_DIM))])
                ydd = np.concatenate([ydd, np.zeros((nh, OUT_DIM))])
                feats = {k: np.concatenate([v, np.repeat(v[-1:], nh, axis=0)]) for k, v in feats.items()}
                t = np.arange(len(y), dtype=float) * d.dt_s
            x = dmp.phase(t)
            t2 = dmp.tau**2
            f_target = (ydd - dmp.alpha_z * (dmp.beta_z * t2 * (y[0] - y) - dmp.tau * yd)) / t2
            phi = dmp._clip(dmp.phi(feats))
            rows.append((phi[:, :, None] * dmp.basis(x)[:, None, :]).reshape(len(x), -1))
            targets.append(f_target)
        A = np.concatenate(rows)
        B = np.concatenate(targets)
        AtA = A.T @ A
        lam = ridge * max(float(np.mean(np.diag(AtA))), 1e-300)
        W = np.linalg.solve(AtA + lam * np.eye(AtA.shape[0]), A.T @ B)  # (n_phi (K+1), 3)
        dmp.weights = W.reshape(skill.n_phi, dmp.n_basis + 1, OUT_DIM).transpose(0, 2, 1).copy()
        return dmp
