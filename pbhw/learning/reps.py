"""Episodic Relative Entropy Policy Search (REPS) over a Gaussian search distribution.

Each iteration samples N parameter vectors θ_i ~ N(μ, diag σ²) (:meth:`REPS.ask`), the caller
runs one episode per sample and hands back the returns R_i (:meth:`REPS.tell`). The update
solves the dual

    g(η) = η ε + η log( (1/N) Σ_i exp(R_i / η) )
         = η ε + max R + η log( (1/N) Σ_i exp((R_i − max R) / η) )   (max-subtraction)

for the temperature η > 0 (over log η, bounded), weights the samples by
w_i ∝ exp((R_i − max R) / η) (normalised to sum 1) and refits the Gaussian by weighted maximum
likelihood: μ' = Σ w_i θ_i, σ'² = Σ w_i (θ_i − μ')², floored at ``min_std``².

dg/dη = ε − KL(w ‖ uniform) with the sample KL Σ_i w_i log(N w_i), so at the optimum the
sample KL equals ε (whenever ε < log N and the returns are not all equal); the dual is solved by
bracketing that root in log η (Brent), which reaches it to ~1e-10.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import brentq, minimize_scalar

from pbhw.errors import ConfigError
from pbhw.samples import FloatArray


def _log_mean_exp(z: FloatArray) -> float:
    m = float(np.max(z))
    return m + math.log(float(np.mean(np.exp(z - m))))


def reps_dual(eta: float, returns: ArrayLike, epsilon: float) -> float:
    """g(η) = η ε + η log mean exp(R / η), evaluated with the max-subtraction trick."""
    R = np.asarray(returns, dtype=float)
    return float(eta * epsilon + eta * _log_mean_exp(R / eta))


def reps_weights(eta: float, returns: ArrayLike) -> FloatArray:
    """Normalised weights w_i ∝ exp((R_i − max R) / η), (N,), summing to 1."""
    R = np.asarray(returns, dtype=float)
    w = np.exp((R - R.max()) / eta)
    return np.asarray(w / w.sum())


def sample_kl(weights: ArrayLike) -> float:
    """KL of normalised weights w.r.t. uniform: Σ w log(N w) (0 · log 0 = 0) [nats]."""
    w = np.asarray(weights, dtype=float)
    nz = w > 0
    return float(np.sum(w[nz] * np.log(len(w) * w[nz])))


def solve_eta(returns: ArrayLike, epsilon: float) -> float:
    """The dual's minimiser η* > 0, where the sample KL of the weights equals ε.

    The bracket is [1e-9, 1e9] × the return range. If ε is not reachable (all returns equal:
    KL = 0 for every η; ε ≥ the largest reachable KL, log(N / #maxima)), the bound closest to
    the root is returned (uniform weights, or all weight on the best samples).
    """
    R = np.asarray(returns, dtype=float)
    span = float(R.max() - R.min())
    if not span > 0:
        return math.inf
    lo, hi = math.log(1e-9 * span), math.log(1e9 * span)

    def kl_gap(log_eta: float) -> float:
        return sample_kl(reps_weights(math.exp(log_eta), R)) - epsilon

    g_lo, g_hi = kl_gap(lo), kl_gap(hi)
    if g_lo <= 0:  # even the sharpest weighting stays below ε
        return math.exp(lo)
    if g_hi >= 0:
        return math.exp(hi)
    try:
        log_eta = brentq(kl_gap, lo, hi, xtol=1e-14, rtol=1e-14, maxiter=500)
    except (ValueError, RuntimeError):  # pragma: no cover - fallback: minimise the dual itself
        res = minimize_scalar(
            lambda le: reps_dual(math.exp(le), R, epsilon), bounds=(lo, hi), method="bounded", options={"xatol": 1e-12}
        )
        log_eta = float(res.x)
    return math.exp(float(log_eta))


@dataclass(frozen=True)
class REPSUpdate:
    """What one :meth:`REPS.tell` did.

    Attributes:
        eta: Temperature η*.
        kl: Sample KL Σ w log(N w) of the weights [nats] (= ε at the optimum).
        dual: g(η*).
        weights: Normalised sample weights (N,).
        mean_return, max_return: Of the batch.
        effective_samples: 1 / Σ w².
    """

    eta: float
    kl: float
    dual: float
    weights: FloatArray
    mean_return: float
    max_return: float
    effective_samples: float


class REPS:
    """Episodic REPS with a diagonal Gaussian search distribution; seeded ask/tell.

    Args:
        mean: Initial mean μ (D,).
        std: Initial standard deviation σ, scalar or (D,), > 0.
        epsilon: KL bound ε [nats], 0 < ε.
        min_std: Floor on σ after every update, scalar or (D,), ≥ 0.
        seed: Seed of the sampler (numpy Generator).
    """

    def __init__(
        self,
        mean: ArrayLike,
        std: ArrayLike,
        epsilon: float = 0.5,
        min_std: ArrayLike = 1e-6,
        seed: int | None = 0,
    ) -> None:
        self.mean = np.asarray(mean, dtype=float).ravel().copy()
        d = self.mean.size
        self.std = np.broadcast_to(np.asarray(std, dtype=float), (d,)).copy()
        self.min_std = np.broadcast_to(np.asarray(min_std, dtype=float), (d,)).copy()
        if not epsilon > 0:
            raise ConfigError("reps.epsilon", f"must be > 0, got {epsilon}")
        if np.any(self.std <= 0) or np.any(self.min_std < 0):
            raise ConfigError("reps.std", "std must be > 0 and min_std >= 0")
        self.epsilon = float(epsilon)
        self.rng = np.random.default_rng(seed)
        self.iteration = 0
        self.history: list[REPSUpdate] = []

    @property
    def dim(self) -> int:
        """Number of parameters D."""
        return int(self.mean.size)

    def ask(self, n: int) -> FloatArray:
        """Draw n samples θ_i ~ N(μ, diag σ²), (n, D)."""
        if n < 2:
            raise ConfigError("reps.ask.n", f"need at least 2 samples, got {n}")
        return np.asarray(self.mean + self.std * self.rng.standard_normal((n, self.dim)))

    def tell(self, samples: ArrayLike, returns: ArrayLike) -> REPSUpdate:
        """Update μ, σ from samples (N, D) and their returns (N,) (higher is better)."""
        X = np.asarray(samples, dtype=float)
        R = np.asarray(returns, dtype=float).ravel()
        if X.ndim != 2 or X.shape[1] != self.dim or X.shape[0] != R.size:
            raise ConfigError("reps.tell", f"samples {X.shape} and returns {R.shape} do not match (N, {self.dim})")
        if not (np.all(np.isfinite(X)) and np.all(np.isfinite(R))):
            raise ConfigError("reps.tell", "non-finite samples or returns")
        eta = solve_eta(R, self.epsilon)
        w = reps_weights(eta, R) if math.isfinite(eta) else np.full(R.size, 1.0 / R.size)
        mean = w @ X
        var = w @ (X - mean) ** 2
        self.mean = np.asarray(mean)
        self.std = np.maximum(np.sqrt(var), self.min_std)
        self.iteration += 1
        upd = REPSUpdate(
            eta=eta,
            kl=sample_kl(w),
            dual=reps_dual(eta, R, self.epsilon) if math.isfinite(eta) else float(R.max()),
            weights=w,
            mean_return=float(R.mean()),
            max_return=float(R.max()),
            effective_samples=float(1.0 / np.sum(w**2)),
        )
        self.history.append(upd)
        return upd

    # --- checkpoints (plain arrays and JSON-able values, no pickle) -------------------------
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume bit for bit (mean, std, floors, ε, iteration, rng state)."""
        return {
            "mean": self.mean.tolist(),
            "std": self.std.tolist(),
            "min_std": self.min_std.tolist(),
            "epsilon": self.epsilon,
            "iteration": self.iteration,
            "rng": self.rng.bit_generator.state,
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> REPS:
        """Inverse of :meth:`state_dict`."""
        out = cls(state["mean"], state["std"], state["epsilon"], state["min_std"], seed=0)
        out.iteration = int(state["iteration"])
        out.rng.bit_generator.state = state["rng"]
        return out
