"""Constant-velocity Kalman tracking of the object position g_obj, with outlier gating.

One :class:`ObjectTracker` per detection plane (:class:`PlaneTrackers`: ``far`` tracks
g_obj^f, ``near`` tracks g_obj^n), fed with triangulated points in the base frame.

Model (filterpy ``KalmanFilter``, 6 states)
-------------------------------------------
* state ``x = [p_base_m (3), v_base_m_s (3)]``: position [m] and velocity [m/s] in the base frame;
* motion ``p' = p + dt v``, ``v' = v``, driven by white acceleration noise of
  ``accel_std_m_s2`` (``Q_discrete_white_noise``);
* measurement ``z = p_base_m`` with covariance ``R`` [m^2]: given per update (e.g. from the
  triangulation's first-order covariance, :meth:`ObjectTracker.update_from_triangulation`) or the
  configured ``meas_std_m``.

Gating: before an update the squared Mahalanobis distance of the innovation,
``d2 = y^T S^-1 y`` with ``S = H P H^T + R``, is compared to the chi-square quantile for 3
degrees of freedom at ``gate_probability``; beyond it the measurement is rejected as an outlier
and the track coasts. After ``max_consecutive_rejections`` rejections in a row (the object really
moved, or the track was wrong) the track restarts from the newest measurement.

Age and staleness: ``age_s`` is the time since the last accepted measurement; an estimate
older than ``max_age_s`` is flagged stale (and not valid); a measurement after more than
``restart_after_s`` without an accepted one restarts the track instead of updating it.

Bad input (NaN, wrong shape, a time earlier than the track's) gets a defined, rejected result,
never an exception.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter
from scipy.stats import chi2

from pbhw.errors import InvalidArgumentError
from pbhw.samples import FloatArray
from pbhw.sensing.triangulation import TriangulationResult

_TIME_EPS_S = 1e-9
_H = np.hstack((np.eye(3), np.zeros((3, 3))))


@dataclass(frozen=True, slots=True)
class TrackerConfig:
    """Tuning of an :class:`ObjectTracker`.

    Attributes:
        accel_std_m_s2: Std of the white acceleration noise driving the velocity, [m/s^2].
        meas_std_m: Measurement noise per axis when an update brings none, [m].
        min_meas_std_m: Floor added (in quadrature) to a given measurement noise, [m].
        init_vel_std_m_s: Std of the velocity at track start, [m/s].
        gate_probability: Chi-square (3 dof) probability of the Mahalanobis gate.
        max_consecutive_rejections: Rejections in a row after which the track restarts.
        max_age_s: An estimate whose last accepted update is older is stale, [s].
        restart_after_s: A measurement after this long without an accepted one restarts the
            track, [s].
    """

    accel_std_m_s2: float = 0.2
    meas_std_m: float = 0.005
    min_meas_std_m: float = 0.0005
    init_vel_std_m_s: float = 0.2
    gate_probability: float = 0.999
    max_consecutive_rejections: int = 5
    max_age_s: float = 0.3
    restart_after_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("accel_std_m_s2", "meas_std_m", "init_vel_std_m_s", "max_age_s", "restart_after_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise InvalidArgumentError(f"TrackerConfig.{name} must be finite and > 0, got {value}")
        if not 0.0 < self.gate_probability < 1.0:
            raise InvalidArgumentError(f"TrackerConfig.gate_probability must be in (0, 1), got {self.gate_probability}")
        if self.max_consecutive_rejections < 1:
            raise InvalidArgumentError("TrackerConfig.max_consecutive_rejections must be >= 1")
        if not (math.isfinite(self.min_meas_std_m) and self.min_meas_std_m >= 0.0):
            raise InvalidArgumentError(
                f"TrackerConfig.min_meas_std_m must be finite and >= 0, got {self.min_meas_std_m}"
            )

    @property
    def gate_d2(self) -> float:
        """The gate on the squared Mahalanobis distance (chi-square quantile, 3 dof)."""
        return float(chi2.ppf(self.gate_probability, df=3))


class UpdateOutcome(StrEnum):
    """What a measurement did to the track."""

    ACCEPTED = "accepted"  # fused
    STARTED = "started"  # started (or restarted) the track
    GATED = "gated"  # rejected as an outlier by the Mahalanobis gate
    INVALID = "invalid"  # NaN/Inf, wrong shape, a bad covariance or a time before the track's
    NOT_TRIANGULATED = "not_triangulated"  # the triangulation rejected the pair


@dataclass(frozen=True, slots=True)
class TrackUpdate:
    """Result of one :meth:`ObjectTracker.update`.

    Attributes:
        outcome: What happened.
        mahalanobis_d2: Squared Mahalanobis distance of the innovation (NaN if not computed).
        gate_d2: The gate it was compared to.
    """

    outcome: UpdateOutcome
    mahalanobis_d2: float = math.nan
    gate_d2: float = math.nan

    @property
    def used(self) -> bool:
        """Whether the measurement entered the estimate."""
        return self.outcome in (UpdateOutcome.ACCEPTED, UpdateOutcome.STARTED)


@dataclass(frozen=True, slots=True)
class TrackEstimate:
    """The track at one time.

    Attributes:
        time_s: Time of the estimate, [s].
        p_base_m: Position (3,) in the base frame, [m].
        v_base_m_s: Velocity (3,) in the base frame, [m/s].
        cov_p_m2: Position covariance (3, 3), [m^2].
        age_s: Time since the last accepted measurement, [s].
        stale: ``age_s`` exceeds the tracker's ``max_age_s``.
        n_updates: Measurements fused since the track started.
    """

    time_s: float
    p_base_m: FloatArray
    v_base_m_s: FloatArray
    cov_p_m2: FloatArray
    age_s: float
    stale: bool
    n_updates: int

    @property
    def valid(self) -> bool:
        """Usable by a policy: not stale."""
        return not self.stale


@dataclass
class TrackerCounters:
    """Counts since construction (not cleared by :meth:`ObjectTracker.reset`)."""

    accepted: int = 0
    started: int = 0
    gated: int = 0
    invalid: int = 0
    not_triangulated: int = 0
    resets: int = 0


def _transition(dt_s: float) -> FloatArray:
    F = np.eye(6)
    F[:3, 3:] = dt_s * np.eye(3)
    return F


class ObjectTracker:
    """Constant-velocity Kalman track of one object position (see the module docstring).

    Args:
        name: What it tracks (``"far"``, ``"near"``), for logs.
        config: Tuning.
    """

    def __init__(self, name: str, config: TrackerConfig | None = None) -> None:
        self.name = name
        self.config = config or TrackerConfig()
        self._gate_d2 = self.config.gate_d2
        self._accel_var = self.config.accel_std_m_s2**2
        self.kf = KalmanFilter(dim_x=6, dim_z=3)
        self.kf.H = _H.copy()
        self.counters = TrackerCounters()
        self._started = False
        self._time_s = math.nan  # time of the filter state
        self._last_update_s = math.nan
        self._n_updates = 0
        self._rejections_in_row = 0

    # -- state ------------------------------------------------------------------------------
    @property
    def started(self) -> bool:
        """Whether the track holds an estimate."""
        return self._started

    def reset(self) -> None:
        """Drop the track; the next measurement starts a new one."""
        self._started = False
        self._time_s = self._last_update_s = math.nan
        self._n_updates = 0
        self._rejections_in_row = 0
        self.counters.resets += 1

    def _Q(self, dt_s: float) -> FloatArray:
        return np.asarray(
            Q_discrete_white_noise(dim=2, dt=dt_s, var=self._accel_var, block_size=3, order_by_dim=False), dtype=float
        )

    def _start(self, time_s: float, p_base_m: FloatArray, R_m2: FloatArray) -> TrackUpdate:
        self.kf.x = np.concatenate((p_base_m, np.zeros(3)))
        P = np.zeros((6, 6))
        P[:3, :3] = R_m2
        P[3:, 3:] = self.config.init_vel_std_m_s**2 * np.eye(3)
        self.kf.P = P
        self._started = True
        self._time_s = self._last_update_s = time_s
        self._n_updates = 1
        self._rejections_in_row = 0
        self.counters.started += 1
        return TrackUpdate(UpdateOutcome.STARTED, gate_d2=self._gate_d2)

    def _predict_to(self, time_s: float) -> None:
        dt_s = time_s - self._time_s
        if dt_s > _TIME_EPS_S:
            self.kf.predict(F=_transition(dt_s), Q=self._Q(dt_s))
            self._time_s = time_s

    def _measurement_cov(self, R_m2: FloatArray | None) -> FloatArray | None:
        floor = self.config.min_meas_std_m**2 * np.eye(3)
        if R_m2 is None:
            return self.config.meas_std_m**2 * np.eye(3)
        R = np.asarray(R_m2, dtype=float)
        if R.shape != (3, 3) or not np.isfinite(R).all():
            return None
        R = 0.5 * (R + R.T) + floor
        if np.linalg.eigvalsh(R).min() <= 0.0:
            return None
        return R

    # -- measurements -----------------------------------------------------------------------
    def update(self, time_s: float, p_base_m: FloatArray, R_m2: FloatArray | None = None) -> TrackUpdate:
        """Fuse a position measurement ``p_base_m`` (3,) [m] taken at ``time_s`` [s], with
        covariance ``R_m2`` (3, 3) [m^2] (default: ``meas_std_m`` per axis)."""
        z = np.asarray(p_base_m, dtype=float)
        R = self._measurement_cov(R_m2)
        if (
            z.shape != (3,)
            or not np.isfinite(z).all()
            or R is None
            or not math.isfinite(time_s)
            or (self._started and time_s < self._time_s - _TIME_EPS_S)
        ):
            self.counters.invalid += 1
            return TrackUpdate(UpdateOutcome.INVALID, gate_d2=self._gate_d2)
        if not self._started or time_s - self._last_update_s > self.config.restart_after_s:
            return self._start(time_s, z, R)

        self._predict_to(time_s)
        y = z - _H @ self.kf.x
        S = _H @ self.kf.P @ _H.T + R
        d2 = float(y @ np.linalg.solve(S, y))
        if not d2 <= self._gate_d2:
            self.counters.gated += 1
            self._rejections_in_row += 1
            if self._rejections_in_row >= self.config.max_consecutive_rejections:
                outcome = self._start(time_s, z, R)
                return TrackUpdate(outcome.outcome, mahalanobis_d2=d2, gate_d2=self._gate_d2)
            return TrackUpdate(UpdateOutcome.GATED, mahalanobis_d2=d2, gate_d2=self._gate_d2)
        self.kf.update(z, R=R)
        self._last_update_s = time_s
        self._n_updates += 1
        self._rejections_in_row = 0
        self.counters.accepted += 1
        return TrackUpdate(UpdateOutcome.ACCEPTED, mahalanobis_d2=d2, gate_d2=self._gate_d2)

    def update_from_triangulation(self, result: TriangulationResult, sigma_px: float = 1.0) -> TrackUpdate:
        """Fuse a triangulated point; its measurement noise is the triangulation's first-order
        covariance for ``sigma_px`` [px] of box-centre noise, inflated by the observed
        reprojection error when that is larger. A rejected pair is not fused."""
        if not result.accepted:
            self.counters.not_triangulated += 1
            return TrackUpdate(UpdateOutcome.NOT_TRIANGULATED, gate_d2=self._gate_d2)
        if result.time_s is None:
            self.counters.invalid += 1
            return TrackUpdate(UpdateOutcome.INVALID, gate_d2=self._gate_d2)
        sigma_eff_px = max(float(sigma_px), result.max_reprojection_px)
        return self.update(result.time_s, result.p_base_m, result.covariance_m2(sigma_eff_px))

    # -- output -----------------------------------------------------------------------------
    def estimate(self, time_s: float | None = None) -> TrackEstimate | None:
        """The track predicted to ``time_s`` [s] (default: the time of its newest
        measurement), without changing it; None before the first measurement."""
        if not self._started:
            return None
        t = self._time_s if time_s is None or not math.isfinite(time_s) else max(float(time_s), self._time_s)
        x, P = np.array(self.kf.x, dtype=float).reshape(6), np.array(self.kf.P, dtype=float)
        dt_s = t - self._time_s
        if dt_s > _TIME_EPS_S:
            F = _transition(dt_s)
            x = F @ x
            P = F @ P @ F.T + self._Q(dt_s)
        age_s = t - self._last_update_s
        return TrackEstimate(
            time_s=t,
            p_base_m=x[:3],
            v_base_m_s=x[3:],
            cov_p_m2=P[:3, :3],
            age_s=age_s,
            stale=age_s > self.config.max_age_s,
            n_updates=self._n_updates,
        )


@dataclass
class PlaneTrackers:
    """The two tracks of the blending state: g_obj^f (``far``-plane detections) and g_obj^n
    (``near``-plane detections)."""

    far: ObjectTracker = field(default_factory=lambda: ObjectTracker("far"))
    near: ObjectTracker = field(default_factory=lambda: ObjectTracker("near"))

    @classmethod
    def create(cls, config: TrackerConfig | None = None) -> PlaneTrackers:
        """Both tracks with the same tuning."""
        return cls(ObjectTracker("far", config), ObjectTracker("near", config))

    def reset(self) -> None:
        """Drop both tracks (e.g. at the start of a trial)."""
        self.far.reset()
        self.near.reset()
