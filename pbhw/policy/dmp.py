"""Sensor-fed dynamic movement primitives (paper section III-B, eq. 1–2).

y ∈ R³ is the end-effector position in the base frame [m]; the output ÿ [m/s²] is the desired
end-effector acceleration handed to the operational-space controller::

    ÿ = α_z (β_z τ² (y_0 − y) − τ ẏ) + τ² Σ_j φ_j f(x; w_j)                          (1)
    f(x; w_j) = α_z β_z ( x Σ_k ψ_k(x) w_{j,k} / Σ_k ψ_k(x) + w_{j,0} ψ_0(x) )     (2)

with the phase x(t) = exp(−τ t), τ = 0.5 / T for a skill of standard duration T [s], Gaussian
bases ψ_k and the minimum-jerk basis ψ_0. A distance feature (d^f, d^n) is a ``"target"``
feature: a fixed gain moves the attractor from y_0 to the sensed target as ψ_0 goes 0 → 1 (the
goal-relative DMP); the regression and REPS fit the residual. A briefly invalid feature is held
(:class:`~pbhw.policy.feature_hold.FeatureHold`, limits ``Feature.hold_s``) before it turns
neutral. The weights are an array (n_phi, 3, K + 1); REPS sees ``W.ravel()``. The spring is
critically damped and the forcing bounded, so the output is bounded for any finite weights.

The skills and their features: :mod:`pbhw.policy.skill_spec`; the fit to demonstrations:
:mod:`pbhw.policy.dmp_fitting`. The formulation in full, its limits and why: docs/dmp.md.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from pbhw.control.trajectory import min_jerk_basis
from pbhw.errors import ConfigError
from pbhw.policy.demonstration import Demonstration
from pbhw.policy.dmp_fitting import check_fit_inputs, extract_goals, regression_rows, ridge_weights
from pbhw.policy.feature_hold import FeatureHold
from pbhw.policy.skill_spec import OUT_DIM, SKILLS, Skill
from pbhw.samples import FloatArray
from pbhw.sensing.blending_state import SIZES, AblationMask, BlendingState

DMP_FORMAT = "pbhw.dmp/1"
"""Format tag of :meth:`DMP.state_dict`."""

ATTRACTOR_GAIN = 1.0
"""Fixed gain κ of a ``"target"`` (distance) feature on ψ_0: the spring's attractor moves from
y_0 by κ × (sensed target − y_0) as ψ_0 goes 0 → 1 (see the module docstring). Not a
parameter: the regression and REPS adjust the residual weights around it."""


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
        (:func:`~pbhw.policy.dmp_fitting.extract_goals`) unless given. Per demonstration
        y_0 = y(0), x(t) = exp(−τ t) and φ as the closed loop sees it (:meth:`demo_phi`). The
        regression target is the residual (ÿ − α_z(β_z τ²(y_0 − y) − τ ẏ)) / τ² − (fixed
        attractor-gain term), the regressors φ_i(t) · basis(x(t)) (without the other axes'
        target components, ``target_cross_terms``), solved over all samples of all
        demonstrations with a Tikhonov term ``ridge`` × mean(diag AᵀA).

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
        check_fit_inputs(skill, demos, feature_ridge)
        found_goals, found_targets = extract_goals(skill, demos)
        goals = found_goals if goals is None else goals
        targets = found_targets if targets is None else targets
        dmp = cls(skill, goals=goals, targets=targets, **kwargs)  # type: ignore[arg-type]
        systems = [regression_rows(dmp, d, dmp._clip(dmp.demo_phi(d)), hold_T) for d in demos]
        rows, targets_f = [a for a, _ in systems], [b for _, b in systems]
        dmp.weights = ridge_weights(rows, targets_f, skill, dmp.n_basis, ridge, feature_ridge, target_cross_terms)
        return dmp
