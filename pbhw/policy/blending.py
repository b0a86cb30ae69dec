"""Blending of primitive policies (paper section III-D, eq. 3–7).

The control policy is a convex combination of the primitives' desired accelerations (eq. 3),
``a_t = Σ_m [π^b(s_t, t)]_m π^{p_m}(s_t, t)`` [m/s²], with blend ratios β_t ≥ 0 summing to 1 from
a :class:`BlendingStrategy`: :class:`~pbhw.policy.time_blending.TimeBlendingStrategy` (eq. 4:
softmax of Gaussian time bases times θ, one flat vector for REPS) or
:class:`~pbhw.policy.state_blending.StateBlendingStrategy` (eq. 5: an MLP on s_t with a softmax
output, the deterministic mode of the SAC actor). :class:`BlendedPolicy` applies eq. 6–7 after
each policy step of Δt: ``x_m ← x_m exp(−β_m τ_m Δt)`` and ``y_0,m ← β_m y_0,m + (1 − β_m) y_t``,
so an idle primitive keeps its phase and starts from where the arm is.

Primitives satisfy :class:`BlendablePrimitive` (``x``, ``y0`` (3,) [m], ``tau`` [1/s],
``acceleration(y, yd, state)`` → (3,) [m/s²]; the primitive never advances its own phase under
a blended policy); :class:`DMPPrimitive` adapts a DMP. The strategies' checkpoints:
:mod:`pbhw.policy.blending_checkpoint`. In full: docs/dmp.md, "Blending".
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any, Protocol, runtime_checkable

import numpy as np

from pbhw.errors import InvalidArgumentError
from pbhw.samples import FloatArray
from pbhw.sensing.blending_state import AblationMask, BlendingState

__all__ = [
    "DEFAULT_LOGIT_SCALE",
    "BlendStep",
    "BlendablePrimitive",
    "BlendedPolicy",
    "BlendingStrategy",
    "DMPLike",
    "DMPPrimitive",
    "action_to_ratios",
    "softmax",
    "update_primitives",
]

#: Blend ratios = softmax(DEFAULT_LOGIT_SCALE · a) for a squashed action a ∈ [-1, 1]^M; 5 lets
#: one primitive take up to 1 − 2·e^-10 ≈ 0.9999 of the blend (M = 3), a scale of 1 at most 0.79.
DEFAULT_LOGIT_SCALE = 5.0


def softmax(logits: FloatArray) -> FloatArray:
    """Softmax over the last axis, max-subtracted (no overflow for any finite logits)."""
    z = np.asarray(logits, dtype=np.float64)
    z = z - np.max(z, axis=-1, keepdims=True)
    e = np.exp(z)
    out: FloatArray = e / np.sum(e, axis=-1, keepdims=True)
    return out


def action_to_ratios(action: FloatArray, logit_scale: float = DEFAULT_LOGIT_SCALE) -> FloatArray:
    """Blend ratios (M,) (or (..., M)) from a squashed SAC action a ∈ [-1, 1]^M: softmax(k·a).

    This mapping belongs to the *environment* side of SAC: the agent's action, stored in the
    replay buffer and scored by its log-probability, is a; the softmax is part of how the
    environment turns a into control. The log-probability of a (tanh-squashed Gaussian) stays
    exact, which it would not if the agent emitted the softmax's output (a distribution on the
    simplex whose density the change of variables does not give: softmax is not invertible).
    """
    return softmax(logit_scale * np.asarray(action, dtype=np.float64))


# --------------------------------------------------------------------------- primitives


@runtime_checkable
class BlendablePrimitive(Protocol):
    """What :class:`BlendedPolicy` needs of a primitive (see the module docstring)."""

    x: float
    y0: FloatArray

    @property
    def tau(self) -> float:
        """τ [1/s], read only."""
        ...

    def acceleration(self, y: FloatArray, yd: FloatArray, state: Any) -> FloatArray:
        """Desired acceleration (3,) [m/s²] at the current phase ``x`` and start ``y0``."""
        ...


class _DMPStateLike(Protocol):
    x: float
    y0: FloatArray


class DMPLike(Protocol):
    """The shape of :class:`pbhw.policy.dmp.DMP` that :class:`DMPPrimitive` adapts: ``tau`` [1/s], a
    ``state`` holding phase ``x`` and attractor ``y0`` (3,) [m], ``acceleration(phi, y, yd)``
    (3,) [m/s²] at the state's phase, and ``phi_from_state(state, mask)`` → φ (n_phi,)."""

    tau: float

    @property
    def state(self) -> _DMPStateLike: ...

    def acceleration(self, phi: Any, y: Any = None, yd: Any = None) -> FloatArray: ...

    def phi_from_state(self, state: BlendingState, mask: AblationMask | None = None) -> FloatArray: ...


class DMPPrimitive:
    """Adapter: a DMP (:class:`DMPLike`, e.g. :class:`pbhw.policy.dmp.DMP`) as a
    :class:`BlendablePrimitive`. ``x`` and ``y0`` read and write the DMP's state; the features φ
    come from the :class:`BlendingState` passed to :meth:`acceleration` (under ``mask``), or,
    when that is not a BlendingState, it is taken as φ itself. The DMP's own ``step`` is not
    used: under blending the phase is advanced by eq. 6 alone."""

    def __init__(self, dmp: DMPLike, mask: AblationMask | None = None) -> None:
        self.dmp = dmp
        self.mask = mask

    @property
    def tau(self) -> float:
        return float(self.dmp.tau)

    @property
    def x(self) -> float:
        return float(self.dmp.state.x)

    @x.setter
    def x(self, value: float) -> None:
        self.dmp.state.x = float(value)

    @property
    def y0(self) -> FloatArray:
        return self.dmp.state.y0

    @y0.setter
    def y0(self, value: FloatArray) -> None:
        self.dmp.state.y0 = np.asarray(value, dtype=np.float64).copy()

    def acceleration(self, y: FloatArray, yd: FloatArray, state: Any) -> FloatArray:
        phi = self.dmp.phi_from_state(state, self.mask) if isinstance(state, BlendingState) else state
        return np.asarray(self.dmp.acceleration(phi, y, yd), dtype=np.float64)


def update_primitives(primitives: Sequence[BlendablePrimitive], ratios: FloatArray, y: FloatArray, dt_s: float) -> None:
    """Eq. 6–7 for one policy step of ``dt_s`` [s]: advance each canonical state by its share of
    time and pull each initial position towards the current position ``y`` (3,) [m] by the share
    the primitive does *not* hold. ``ratios`` (M,) must be a convex combination."""
    ratios = np.asarray(ratios, dtype=np.float64)
    if ratios.shape != (len(primitives),):
        raise InvalidArgumentError(f"ratios shape {ratios.shape} != ({len(primitives)},)")
    if dt_s < 0.0:
        raise InvalidArgumentError(f"dt_s must be >= 0, got {dt_s}")
    y = np.asarray(y, dtype=np.float64)
    for prim, beta in zip(primitives, ratios, strict=True):
        b = float(beta)
        prim.x = float(prim.x) * math.exp(-b * float(prim.tau) * dt_s)  # eq. 6
        prim.y0 = b * np.asarray(prim.y0, dtype=np.float64) + (1.0 - b) * y  # eq. 7


# --------------------------------------------------------------------------- strategies


class BlendingStrategy(ABC):
    """π^b: blend ratios (M,) that are ≥ 0 and sum to 1, from time and/or the blending state."""

    @property
    @abstractmethod
    def n_primitives(self) -> int:
        """M, the number of primitives blended."""

    @abstractmethod
    def ratios(self, t_s: float, state: BlendingState | FloatArray | None = None) -> FloatArray:
        """Blend ratios (M,) at time ``t_s`` [s] since the start of the episode and state s_t
        (a :class:`BlendingState` or its vector); a strategy ignores what it does not use."""

    def reset(self) -> None:  # noqa: B027 - optional hook, no-op by default
        """Called at the start of every episode."""

    uses_phases: bool = False
    """Whether it reads :attr:`BlendingState.phases`: only then does :class:`BlendedPolicy` add
    them to s_t (once per policy step)."""


# --------------------------------------------------------------------------- the policy


@dataclass(frozen=True)
class BlendStep:
    """One policy step: the blended acceleration (3,) [m/s²], the ratios (M,), and each
    primitive's own acceleration (M, 3) [m/s²]."""

    acceleration: FloatArray
    ratios: FloatArray
    primitive_accelerations: FloatArray


class BlendedPolicy:
    """Eq. 3 with the eq. 6–7 updates: a_t = Σ_m β_m π^{p_m}, β = strategy.ratios(t, s_t).

    Args:
        primitives: The M primitives (:class:`BlendablePrimitive`), in the strategy's order.
        strategy: π^b.
        update_primitives: Apply eq. 6–7 after each step (True). False leaves phases and initial
            positions to the primitives (for comparisons and tests).
    """

    def __init__(
        self, primitives: Sequence[BlendablePrimitive], strategy: BlendingStrategy, update_primitives: bool = True
    ) -> None:
        if len(primitives) != strategy.n_primitives:
            raise InvalidArgumentError(f"{len(primitives)} primitives, but the strategy blends {strategy.n_primitives}")
        self.primitives = list(primitives)
        self.strategy = strategy
        self.update_primitives = update_primitives

    def reset(self, y: FloatArray) -> None:
        """Start an episode at end-effector position ``y`` (3,) [m]: every phase to 1, every
        initial position to ``y``."""
        y = np.asarray(y, dtype=np.float64)
        for prim in self.primitives:
            prim.x = 1.0
            prim.y0 = y.copy()
        self.strategy.reset()

    def step(self, t_s: float, y: FloatArray, yd: FloatArray, state: Any, dt_s: float) -> BlendStep:
        """The desired acceleration at time ``t_s`` [s] for position ``y`` (3,) [m] and velocity
        ``yd`` (3,) [m/s]; then eq. 6–7 over the step's ``dt_s`` [s]. ``state`` goes to the
        strategy (as s_t) and to every primitive (for its features)."""
        y = np.asarray(y, dtype=np.float64)
        yd = np.asarray(yd, dtype=np.float64)
        if self.strategy.uses_phases and isinstance(state, BlendingState):  # how far each skill has run
            state = replace(state, phases=np.array([float(p.x) for p in self.primitives]))
        ratios = self.strategy.ratios(t_s, state)
        accs = np.stack([np.asarray(p.acceleration(y, yd, state), dtype=np.float64) for p in self.primitives])
        acc = ratios @ accs
        if self.update_primitives:
            update_primitives(self.primitives, ratios, y, dt_s)
        return BlendStep(acc, ratios, accs)
