"""A demonstration of one skill, sampled at a fixed period: end-effector positions and the raw
state values recorded alongside, with their validity; what :meth:`pbhw.policy.dmp.DMP.fit`
regresses on.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from pbhw.errors import ConfigError
from pbhw.policy.skill_spec import OUT_DIM
from pbhw.samples import FloatArray


@dataclass
class Demonstration:
    """One demonstration sampled at a fixed period.

    Attributes:
        dt_s: Sample period [s].
        y: End-effector positions [m], (N, 3).
        features: Raw state values recorded alongside, per source entry (N, dim) in its unit.
            A ``<entry>_valid`` key (N,) or (N, 1), 0/1, marks the samples where the entry was
            valid (all valid when absent); invalid samples are held / neutralised exactly as the
            closed loop does (:class:`pbhw.policy.feature_hold.FeatureHold`).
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
