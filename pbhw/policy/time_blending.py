"""Time-based blending (paper section III-D, eq. 4): β(t) = softmax_m(Σ_l ψ_l(t) θ_{l,m}) with
Gaussian time bases ψ_l; its parameters θ are one flat vector for episodic REPS. Checkpoints:
:mod:`pbhw.policy.blending_checkpoint`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pbhw.errors import InvalidArgumentError
from pbhw.policy.blending import BlendingStrategy, softmax
from pbhw.policy.blending_checkpoint import BlendingCheckpointError, check_format, read_checkpoint
from pbhw.samples import FloatArray
from pbhw.sensing.blending_state import BlendingState

__all__ = ["TimeBlendingStrategy"]

_TIME_FORMAT = "pbhw.blending.time/1"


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
        check_format(ckpt, _TIME_FORMAT, source)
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
        ckpt = read_checkpoint(path)
        check_format(ckpt, _TIME_FORMAT, str(path))
        if n_primitives is not None and int(ckpt["n_primitives"]) != n_primitives:
            raise BlendingCheckpointError(
                f"{path}: checkpoint blends {ckpt['n_primitives']} primitives, expected {n_primitives}"
            )
        strategy = cls(
            int(ckpt["n_primitives"]), int(ckpt["n_bases"]), float(ckpt["duration_s"]), float(ckpt["width_s"])
        )
        strategy.load_state_dict(ckpt, source=str(path))
        return strategy

