"""Blending of primitive policies (paper section III-D, eq. 3–7).

The control policy is a convex combination of the primitives' desired accelerations (eq. 3),
``a_t = Σ_m [π^b(s_t, t)]_m π^{p_m}(s_t, t)`` [m/s²], with blend ratios β_t ≥ 0 summing to 1 from
:class:`TimeBlendingStrategy` (eq. 4: softmax of Gaussian time bases times θ, one flat vector
for REPS) or :class:`StateBlendingStrategy` (eq. 5: an MLP on s_t with a softmax output, the
deterministic mode of the SAC actor). :class:`BlendedPolicy` applies eq. 6–7 after each policy
step of Δt: ``x_m ← x_m exp(−β_m τ_m Δt)`` and ``y_0,m ← β_m y_0,m + (1 − β_m) y_t``, so an idle
primitive keeps its phase and starts from where the arm is.

Primitives satisfy :class:`BlendablePrimitive` (``x``, ``y0`` (3,) [m], ``tau`` [1/s],
``acceleration(y, yd, state)`` → (3,) [m/s²]; the primitive never advances its own phase under
a blended policy); :class:`DMPPrimitive` adapts a DMP. Checkpoints are ``weights_only``
torch files carrying their shapes and mask (:class:`BlendingCheckpointError` on a mismatch).
In full: docs/dmp.md, "Blending".
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn

from pbhw.errors import InvalidArgumentError, PbhwError
from pbhw.samples import FloatArray
from pbhw.sensing.blending_state import AblationMask, BlendingState, BlendObservation, TargetHold

__all__ = [
    "DEFAULT_LOGIT_SCALE",
    "BlendActor",
    "BlendStep",
    "BlendablePrimitive",
    "BlendedPolicy",
    "BlendingCheckpointError",
    "BlendingStrategy",
    "DMPLike",
    "DMPPrimitive",
    "StateBlendingStrategy",
    "TimeBlendingStrategy",
    "action_to_ratios",
    "softmax",
    "update_primitives",
]

#: Blend ratios = softmax(DEFAULT_LOGIT_SCALE · a) for a squashed action a ∈ [-1, 1]^M; 5 lets
#: one primitive take up to 1 − 2·e^-10 ≈ 0.9999 of the blend (M = 3), a scale of 1 at most 0.79.
DEFAULT_LOGIT_SCALE = 5.0

_STATE_FORMAT = "pbhw.blending.state/1"
_TIME_FORMAT = "pbhw.blending.time/1"


class BlendingCheckpointError(PbhwError, ValueError):
    """A blending checkpoint is malformed or was made for another state size, number of
    primitives, ablation mask or strategy kind."""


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


class TimeBlendingStrategy(BlendingStrategy):
    """Eq. 4: β(t) = softmax_m(Σ_l ψ_l(t) θ_{l,m}).

    ψ_l are L Gaussian bases in time with centres evenly spaced on [0, duration_s] and a common
    width (by default half the centre spacing), normalised to sum to 1 at every t (so θ_{l,m} is
    close to primitive m's logit near centre l, and beyond the ends the nearest basis holds).

    Args:
        n_primitives: M.
        n_bases: L.
        duration_s: Time span the bases cover [s].
        width_s: Standard deviation of each basis [s]; default half the centre spacing.
        theta: Initial parameters (L·M,) or (L, M); default zeros (equal blend).
    """

    def __init__(
        self,
        n_primitives: int,
        n_bases: int,
        duration_s: float,
        width_s: float | None = None,
        theta: FloatArray | None = None,
    ) -> None:
        if n_primitives < 1 or n_bases < 1:
            raise InvalidArgumentError(f"need n_primitives >= 1 and n_bases >= 1, got {n_primitives}, {n_bases}")
        if not duration_s > 0.0:
            raise InvalidArgumentError(f"duration_s must be > 0, got {duration_s}")
        self._m = int(n_primitives)
        self.n_bases = int(n_bases)
        self.duration_s = float(duration_s)
        self.centres_s: FloatArray = (
            np.linspace(0.0, self.duration_s, self.n_bases) if self.n_bases > 1 else np.array([0.5 * self.duration_s])
        )
        spacing = self.duration_s / max(self.n_bases - 1, 1)
        self.width_s = float(width_s) if width_s is not None else 0.5 * spacing
        if not self.width_s > 0.0:
            raise InvalidArgumentError(f"width_s must be > 0, got {self.width_s}")
        self._theta: FloatArray = np.zeros((self.n_bases, self._m))
        if theta is not None:
            self.theta = theta

    @property
    def n_primitives(self) -> int:
        return self._m

    @property
    def n_params(self) -> int:
        """L·M, the length of :attr:`theta`."""
        return self.n_bases * self._m

    @property
    def theta(self) -> FloatArray:
        """θ as a flat copy (L·M,), row-major over (l, m): θ_{l,m} = theta[l·M + m]."""
        return self._theta.reshape(-1).copy()

    @theta.setter
    def theta(self, value: FloatArray) -> None:
        v = np.asarray(value, dtype=np.float64)
        if v.size != self.n_params:
            raise InvalidArgumentError(
                f"theta has {v.size} values, expected L·M = {self.n_bases}·{self._m} = {self.n_params}"
            )
        if not np.all(np.isfinite(v)):
            raise InvalidArgumentError("theta must be finite")
        self._theta = v.reshape(self.n_bases, self._m).copy()

    def bases(self, t_s: float | FloatArray) -> FloatArray:
        """Normalised ψ_l(t): (L,) for a scalar t [s], (T, L) for an array of T times."""
        t = np.asarray(t_s, dtype=np.float64)
        logits = -0.5 * ((t[..., None] - self.centres_s) / self.width_s) ** 2
        return softmax(logits)

    def logits(self, t_s: float | FloatArray) -> FloatArray:
        """Σ_l ψ_l(t) θ_{l,m}: (M,) for a scalar t, (T, M) for an array of times."""
        out: FloatArray = self.bases(t_s) @ self._theta
        return out

    def ratios(self, t_s: float, state: BlendingState | FloatArray | None = None) -> FloatArray:
        return softmax(self.logits(float(t_s)))

    def ratios_over(self, t_s: FloatArray) -> FloatArray:
        """Blend ratios (T, M) at each of the times ``t_s`` (T,) [s]."""
        return softmax(self.logits(np.asarray(t_s, dtype=np.float64)))

    # checkpoints ---------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Plain dict of numbers and a tensor, loadable with ``weights_only=True``."""
        return {
            "format": _TIME_FORMAT,
            "n_primitives": self._m,
            "n_bases": self.n_bases,
            "duration_s": self.duration_s,
            "width_s": self.width_s,
            "theta": torch.from_numpy(self._theta.copy()),
        }

    def save(self, path: str | Path) -> None:
        torch.save(self.state_dict(), Path(path))

    def load_state_dict(self, ckpt: dict[str, Any], *, source: str = "checkpoint") -> None:
        """Take θ from ``ckpt``; its M, L, duration and width must match this strategy's."""
        _check_format(ckpt, _TIME_FORMAT, source)
        mine = {
            "n_primitives": self._m,
            "n_bases": self.n_bases,
            "duration_s": self.duration_s,
            "width_s": self.width_s,
        }
        for key, want in mine.items():
            got = ckpt.get(key)
            if got is None or not math.isclose(float(got), float(want), rel_tol=1e-12, abs_tol=1e-12):
                raise BlendingCheckpointError(
                    f"{source}: time-blending checkpoint has {key}={got}, this strategy has {key}={want}"
                )
        self.theta = np.asarray(ckpt["theta"], dtype=np.float64)

    @classmethod
    def load(cls, path: str | Path, n_primitives: int | None = None) -> TimeBlendingStrategy:
        """A strategy rebuilt from a checkpoint; ``n_primitives``, when given, must match."""
        ckpt = _load(path)
        _check_format(ckpt, _TIME_FORMAT, str(path))
        if n_primitives is not None and int(ckpt["n_primitives"]) != n_primitives:
            raise BlendingCheckpointError(
                f"{path}: checkpoint blends {ckpt['n_primitives']} primitives, expected {n_primitives}"
            )
        strategy = cls(
            int(ckpt["n_primitives"]), int(ckpt["n_bases"]), float(ckpt["duration_s"]), float(ckpt["width_s"])
        )
        strategy.load_state_dict(ckpt, source=str(path))
        return strategy


class BlendActor(nn.Module):
    """The SAC actor over R^M: s_t → (mean, log σ) of a Gaussian whose sample u is squashed,
    a = tanh(u) ∈ (-1, 1)^M; blend ratios = softmax(logit_scale · a) (see :func:`action_to_ratios`).

    Trunk: input normalisation (s − offset) / scale, then two hidden layers of ``hidden`` units
    with ReLU. The normalisation (``obs_offset``, ``obs_scale``, (D,)) is a buffer saved with the
    weights; set it with :meth:`set_normalization` (pixels, newtons and metres differ by orders
    of magnitude in s_t).
    """

    LOG_STD_MIN = -5.0
    LOG_STD_MAX = 2.0

    obs_offset: torch.Tensor
    obs_scale: torch.Tensor

    def __init__(self, state_dim: int, n_primitives: int, hidden: int = 256, logit_scale: float = DEFAULT_LOGIT_SCALE):
        super().__init__()
        if state_dim < 1 or n_primitives < 1:
            raise InvalidArgumentError(f"need state_dim >= 1 and n_primitives >= 1, got {state_dim}, {n_primitives}")
        self.state_dim = int(state_dim)
        self.n_primitives = int(n_primitives)
        self.hidden = int(hidden)
        self.logit_scale = float(logit_scale)
        self.register_buffer("obs_offset", torch.zeros(self.state_dim, dtype=torch.float32))
        self.register_buffer("obs_scale", torch.ones(self.state_dim, dtype=torch.float32))
        self.trunk = nn.Sequential(
            nn.Linear(self.state_dim, self.hidden), nn.ReLU(), nn.Linear(self.hidden, self.hidden), nn.ReLU()
        )
        self.mean = nn.Linear(self.hidden, self.n_primitives)
        self.log_std = nn.Linear(self.hidden, self.n_primitives)

    def set_normalization(self, offset: FloatArray, scale: FloatArray) -> None:
        """Inputs are fed as (s − offset) / scale; ``scale`` entries must be > 0 (D,)."""
        off = torch.as_tensor(np.asarray(offset, dtype=np.float32).reshape(-1))
        sc = torch.as_tensor(np.asarray(scale, dtype=np.float32).reshape(-1))
        if off.shape != (self.state_dim,) or sc.shape != (self.state_dim,):
            raise InvalidArgumentError(
                f"normalisation must be ({self.state_dim},), got {tuple(off.shape)}, {tuple(sc.shape)}"
            )
        if not bool(torch.all(sc > 0)):
            raise InvalidArgumentError("normalisation scale must be > 0")
        self.obs_offset.copy_(off)
        self.obs_scale.copy_(sc)

    def normalize(self, obs: torch.Tensor) -> torch.Tensor:
        """(s − offset) / scale, (B, D) → (B, D)."""
        return (obs - self.obs_offset) / self.obs_scale

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, log σ), each (B, M), from raw states (B, D); log σ clamped to [-5, 2]."""
        h = self.trunk(self.normalize(obs))
        log_std = torch.clamp(self.log_std(h), self.LOG_STD_MIN, self.LOG_STD_MAX)
        return self.mean(h), log_std

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised sample a = tanh(μ + σ ε) (B, M) and its exact log-density (B,),
        log π(a|s) = log N(u; μ, σ) − Σ_i log(1 − tanh(u_i)²)."""
        mean, log_std = self(obs)
        std = log_std.exp()
        eps = torch.randn(mean.shape, generator=generator, dtype=mean.dtype)
        u = mean + std * eps
        log_normal = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2.0 * math.pi)).sum(-1)
        # log(1 − tanh(u)²) = 2 (log 2 − u − softplus(−2u)), stable for large |u|.
        log_jac = (2.0 * (math.log(2.0) - u - nn.functional.softplus(-2.0 * u))).sum(-1)
        return torch.tanh(u), log_normal - log_jac

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        """The mode used for evaluation: a = tanh(μ(s)) (B, M)."""
        mean, _ = self(obs)
        return torch.tanh(mean)

    def blend(self, obs: torch.Tensor) -> torch.Tensor:
        """Deterministic blend ratios softmax(logit_scale · tanh(μ(s))) (B, M)."""
        return torch.softmax(self.logit_scale * self.deterministic(obs), dim=-1)


class StateBlendingStrategy(BlendingStrategy):
    """Eq. 5: β = softmax(k · tanh(μ(s_t))), the SAC actor's deterministic mode.

    Args:
        actor: The network (shared with :class:`pbhw.learning.sac.SAC` while training).
        mask: Which entries of the :class:`BlendingState` the strategy sees (ablations).
        hold_targets: The network sees a lost d^f / d^n held where it was last seen
            (:class:`pbhw.sensing.blending_state.TargetHold`), as the skills do; what it was trained on.
        phases: The network also sees the primitives' canonical states
            (:class:`pbhw.sensing.blending_state.BlendObservation`); what it was trained on.
        closing_window_s: The network also sees |d^n|'s closing speed over this window [s]
            (0: not; :class:`pbhw.sensing.blending_state.BlendObservation`); what it was trained on.
    """

    def __init__(
        self, actor: BlendActor, mask: AblationMask | None = None, hold_targets: bool = False, phases: bool = False,
        closing_window_s: float = 0.0,
    ) -> None:  # fmt: skip
        self.actor = actor
        self.observe = BlendObservation(mask, hold_targets, actor.n_primitives if phases else 0, closing_window_s)
        self.mask = self.observe.mask

    @property
    def hold(self) -> TargetHold | None:
        return self.observe.hold

    @property
    def phases(self) -> bool:
        return self.observe.n_phases > 0

    @property
    def uses_phases(self) -> bool:  # type: ignore[override]
        return self.phases

    def reset(self) -> None:
        self.observe.reset()

    @classmethod
    def create(
        cls,
        state_dim: int | None = None,
        n_primitives: int = 3,
        mask: AblationMask | None = None,
        hidden: int = 256,
        logit_scale: float = DEFAULT_LOGIT_SCALE,
        seed: int = 0,
        hold_targets: bool = False,
        phases: bool = False,
        closing_window_s: float = 0.0,
    ) -> StateBlendingStrategy:
        """A strategy with freshly initialised weights (seeded, global RNG untouched); D is
        the observation's unless given."""
        if state_dim is None:
            state_dim = BlendObservation(None, hold_targets, n_primitives if phases else 0, closing_window_s).size()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            actor = BlendActor(state_dim, n_primitives, hidden, logit_scale)
        return cls(actor, mask, hold_targets, phases, closing_window_s)

    @property
    def n_primitives(self) -> int:
        return self.actor.n_primitives

    @property
    def state_dim(self) -> int:
        """D, the length of s_t the network takes."""
        return self.actor.state_dim

    def state_vector(self, state: BlendingState | FloatArray | None) -> FloatArray:
        """s_t (D,): a BlendingState is flattened under this strategy's mask."""
        if state is None:
            raise InvalidArgumentError("the state-dependent strategy needs the blending state s_t")
        vec = self.observe(state) if isinstance(state, BlendingState) else np.asarray(state, dtype=np.float64)
        if vec.shape != (self.state_dim,):
            raise InvalidArgumentError(f"state has shape {vec.shape}, the strategy takes ({self.state_dim},)")
        return vec

    def ratios(self, t_s: float, state: BlendingState | FloatArray | None = None) -> FloatArray:
        obs = torch.as_tensor(self.state_vector(state), dtype=torch.float32)[None]
        with torch.no_grad():
            out = self.actor.blend(obs)[0]
        # Renormalise in float64 so the ratios sum to 1 to machine precision.
        r = out.double().numpy()
        result: FloatArray = r / r.sum()
        return result

    # checkpoints ---------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Plain dict of tensors, numbers and strings, loadable with ``weights_only=True``."""
        return {
            "format": _STATE_FORMAT,
            "state_dim": self.actor.state_dim,
            "n_primitives": self.actor.n_primitives,
            "hidden": self.actor.hidden,
            "logit_scale": self.actor.logit_scale,
            "mask": str(self.mask),
            "hold_targets": self.hold is not None,
            "phases": self.phases,
            "closing_window_s": self.observe.closing_window_s,
            "actor": self.actor.state_dict(),
        }

    def save(self, path: str | Path) -> None:
        torch.save(self.state_dict(), Path(path))

    def load_state_dict(self, ckpt: dict[str, Any], *, source: str = "checkpoint") -> None:
        """Take the weights from ``ckpt``; its D, M, width and mask must match this strategy's."""
        _check_format(ckpt, _STATE_FORMAT, source)
        mine: dict[str, Any] = {
            "state_dim": self.actor.state_dim,
            "n_primitives": self.actor.n_primitives,
            "hidden": self.actor.hidden,
        }
        for key, want in mine.items():
            if ckpt.get(key) != want:
                raise BlendingCheckpointError(
                    f"{source}: state-blending checkpoint has {key}={ckpt.get(key)}, this strategy has {key}={want}"
                )
        if str(ckpt.get("mask")) != str(self.mask):
            raise BlendingCheckpointError(
                f"{source}: checkpoint was trained with ablation mask {ckpt.get('mask')!r}, this strategy uses "
                f"{str(self.mask)!r}"
            )
        self.actor.logit_scale = float(ckpt["logit_scale"])
        self.actor.load_state_dict(ckpt["actor"])

    @classmethod
    def load(
        cls,
        path: str | Path,
        state_dim: int | None = None,
        n_primitives: int | None = None,
        mask: AblationMask | None = None,
    ) -> StateBlendingStrategy:
        """A strategy rebuilt from a checkpoint. ``state_dim``, ``n_primitives`` and ``mask``,
        when given, must match what the checkpoint was made for, else
        :class:`BlendingCheckpointError`."""
        ckpt = _load(path)
        _check_format(ckpt, _STATE_FORMAT, str(path))
        for key, want in (("state_dim", state_dim), ("n_primitives", n_primitives)):
            if want is not None and ckpt.get(key) != want:
                raise BlendingCheckpointError(f"{path}: checkpoint has {key}={ckpt.get(key)}, expected {key}={want}")
        ckpt_mask = AblationMask.parse(str(ckpt["mask"]))
        if mask is not None and str(mask) != str(ckpt_mask):
            raise BlendingCheckpointError(
                f"{path}: checkpoint was trained with ablation mask {str(ckpt_mask)!r}, expected {str(mask)!r}"
            )
        actor = BlendActor(
            int(ckpt["state_dim"]), int(ckpt["n_primitives"]), int(ckpt["hidden"]), float(ckpt["logit_scale"])
        )
        strategy = cls(actor, ckpt_mask, bool(ckpt.get("hold_targets", False)), bool(ckpt.get("phases", False)))
        strategy.load_state_dict(ckpt, source=str(path))
        return strategy


def _load(path: str | Path) -> dict[str, Any]:
    try:
        ckpt = torch.load(Path(path), map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as exc:  # unpickling refused or corrupt file
        raise BlendingCheckpointError(f"{path}: not a readable blending checkpoint ({exc})") from exc
    if not isinstance(ckpt, dict):
        raise BlendingCheckpointError(f"{path}: not a blending checkpoint (a {type(ckpt).__name__})")
    return ckpt


def _check_format(ckpt: dict[str, Any], expected: str, source: str) -> None:
    fmt = ckpt.get("format")
    if fmt != expected:
        raise BlendingCheckpointError(f"{source}: checkpoint format {fmt!r}, expected {expected!r}")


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
