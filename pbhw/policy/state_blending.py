"""State-based blending (paper section III-D, eq. 5): β = softmax(k · tanh(μ(s_t))), an MLP on
the blending state s_t, the deterministic mode of the SAC actor (:class:`BlendActor`, trained by
:mod:`pbhw.learning.sac`). Checkpoints: :mod:`pbhw.policy.blending_checkpoint`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from pbhw.errors import InvalidArgumentError
from pbhw.policy.blending import DEFAULT_LOGIT_SCALE, BlendingStrategy
from pbhw.policy.blending_checkpoint import BlendingCheckpointError, check_format, read_checkpoint
from pbhw.samples import FloatArray
from pbhw.sensing.blending_state import AblationMask, BlendingState, BlendObservation, TargetHold

__all__ = ["BlendActor", "StateBlendingStrategy"]

_STATE_FORMAT = "pbhw.blending.state/1"


class BlendActor(nn.Module):
    """The SAC actor over R^M: s_t → (mean, log σ) of a Gaussian whose sample u is squashed,
    a = tanh(u) ∈ (-1, 1)^M; blend ratios = softmax(logit_scale · a)
    (see :func:`pbhw.policy.blending.action_to_ratios`).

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
        check_format(ckpt, _STATE_FORMAT, source)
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
        ckpt = read_checkpoint(path)
        check_format(ckpt, _STATE_FORMAT, str(path))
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
