"""The constant-velocity Kalman track of g_obj: better than raw triangulation in the sim
rig's geometry, Mahalanobis gating, restart, staleness, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pbhw.control.kinematics import ArmKinematics
from pbhw.control.workspace import R_O_EE_DOWN
from pbhw.franka_constants import Q_READY_RAD
from pbhw.rig import resolve_config
from pbhw.samples import FloatArray
from pbhw.sensing.object_tracker import ObjectTracker, PlaneTrackers, TrackerConfig, UpdateOutcome
from pbhw.sensing.triangulation import Rejection, TriangulationResult, TwoViewTriangulator
from pbhw.sim.ground_truth_calibration import write_ground_truth_calibrations
from pbhw.sim.world import SimWorld

PERIOD_S = 1.0 / 33.0
SIGMA_PX = 1.0
TIP_M = np.array([0.55, 0.0, 0.50])  # fingertip above the task object, finger down
OBJECT_M = np.array([0.58, 0.02, 0.15])  # ~0.34 m below the finger camera


@pytest.fixture(scope="module")
def triangulator(kinematics: ArmKinematics, tmp_path_factory: pytest.TempPathFactory) -> TwoViewTriangulator:
    config = resolve_config("sim")
    paths = write_ground_truth_calibrations(tmp_path_factory.mktemp("calib"), SimWorld(config).model, config)
    return TwoViewTriangulator.from_files(paths["finger_camera"], paths["fixed_camera"], kinematics)


@pytest.fixture(scope="module")
def q_view(triangulator: TwoViewTriangulator) -> FloatArray:
    return triangulator.kinematics.inverse_kinematics(TIP_M, R_O_EE_DOWN, Q_READY_RAD)


def measure(
    tri: TwoViewTriangulator, q: FloatArray, p_base_m: FloatArray, t_s: float, rng: np.random.Generator
) -> TriangulationResult:
    """Triangulation of ``p_base_m`` from box centres with 1 px noise."""
    uv_a = tri.finger_view(q).project_px(p_base_m)[0] + rng.normal(0.0, SIGMA_PX, 2)
    uv_b = tri.fixed_view.project_px(p_base_m)[0] + rng.normal(0.0, SIGMA_PX, 2)
    return tri.triangulate(uv_a, q, uv_b, time_s=t_s)


def run_sequence(
    tri: TwoViewTriangulator, q: FloatArray, velocity_m_s: FloatArray, n: int, seed: int
) -> tuple[FloatArray, FloatArray]:
    """Raw and tracked 3-D errors [m] over ``n`` frames of a point moving at ``velocity_m_s``."""
    rng = np.random.default_rng(seed)
    tracker = ObjectTracker("far")
    raw, tracked, used = [], [], 0
    for k in range(n):
        t = k * PERIOD_S
        p_true = OBJECT_M + velocity_m_s * t
        result = measure(tri, q, p_true, t, rng)
        assert result.accepted
        used += tracker.update_from_triangulation(result, SIGMA_PX).used
        estimate = tracker.estimate(t)
        assert estimate is not None and estimate.valid and estimate.n_updates == used
        raw.append(np.linalg.norm(result.p_base_m - p_true))
        tracked.append(np.linalg.norm(estimate.p_base_m - p_true))
    assert used >= 0.98 * n  # a 0.999 gate rarely rejects a good measurement
    return np.array(raw), np.array(tracked)


@pytest.mark.parametrize(("label", "velocity_m_s"), [("static", (0.0, 0.0, 0.0)), ("slow", (0.02, -0.01, 0.0))])
def test_tracked_estimate_beats_raw(
    triangulator: TwoViewTriangulator, q_view: FloatArray, label: str, velocity_m_s: tuple[float, float, float]
) -> None:
    raw, tracked = run_sequence(triangulator, q_view, np.array(velocity_m_s), 90, seed=51)
    settled = slice(30, None)  # after ~1 s
    raw_mm, tracked_mm = 1e3 * np.median(raw[settled]), 1e3 * np.median(tracked[settled])
    print(f"{label}: median raw {raw_mm:.2f} mm, tracked {tracked_mm:.2f} mm")
    assert tracked_mm < 0.6 * raw_mm


def test_injected_outlier_is_gated(triangulator: TwoViewTriangulator, q_view: FloatArray) -> None:
    rng = np.random.default_rng(52)
    tracker = ObjectTracker("far")
    for k in range(30):
        tracker.update_from_triangulation(measure(triangulator, q_view, OBJECT_M, k * PERIOD_S, rng), SIGMA_PX)
    before = tracker.estimate(30 * PERIOD_S)  # predicted to the outlier's time
    assert before is not None
    outlier = tracker.update(30 * PERIOD_S, OBJECT_M + np.array([0.03, 0.0, 0.0]))
    assert outlier.outcome is UpdateOutcome.GATED and not outlier.used
    assert outlier.mahalanobis_d2 > outlier.gate_d2 == pytest.approx(16.266, abs=1e-3)  # chi2(3) at 0.999
    after = tracker.estimate()
    assert after is not None
    np.testing.assert_allclose(after.p_base_m, before.p_base_m, atol=1e-12)  # coasted, not pulled
    assert tracker.counters.gated == 1 and after.n_updates == 30
    # The track goes on with the next good measurement.
    good = measure(triangulator, q_view, OBJECT_M, 31 * PERIOD_S, rng)
    assert tracker.update_from_triangulation(good, SIGMA_PX).outcome is UpdateOutcome.ACCEPTED


def test_consistent_jump_restarts_the_track() -> None:
    config = TrackerConfig(max_consecutive_rejections=3)
    tracker = ObjectTracker("near", config)
    p0, p1 = np.array([0.5, 0.0, 0.1]), np.array([0.5, 0.2, 0.1])
    for k in range(20):
        tracker.update(k * PERIOD_S, p0)
    outcomes = [tracker.update((20 + k) * PERIOD_S, p1).outcome for k in range(3)]
    assert outcomes == [UpdateOutcome.GATED, UpdateOutcome.GATED, UpdateOutcome.STARTED]
    estimate = tracker.estimate()
    assert estimate is not None
    np.testing.assert_allclose(estimate.p_base_m, p1)
    assert estimate.n_updates == 1


def test_age_staleness_and_restart_after_a_gap() -> None:
    config = TrackerConfig(max_age_s=0.3, restart_after_s=1.0)
    tracker = ObjectTracker("far", config)
    assert tracker.estimate() is None and not tracker.started
    p = np.array([0.6, 0.0, 0.1])
    for k in range(10):
        tracker.update(k * PERIOD_S, p)
    t_last = 9 * PERIOD_S
    fresh = tracker.estimate(t_last + 0.1)
    stale = tracker.estimate(t_last + 0.5)
    assert fresh is not None and stale is not None
    assert fresh.valid and fresh.age_s == pytest.approx(0.1)
    assert stale.stale and not stale.valid and stale.age_s == pytest.approx(0.5)
    assert np.trace(stale.cov_p_m2) > np.trace(fresh.cov_p_m2)  # uncertainty grows while coasting
    assert tracker.update(t_last + 2.0, p + 0.5).outcome is UpdateOutcome.STARTED  # far away, but after a gap


@pytest.mark.parametrize(
    ("time_s", "p", "R"),
    [
        (1.0, (np.nan, 0.0, 0.0), None),
        (1.0, (0.0, 0.0), None),
        (math.inf, (0.5, 0.0, 0.1), None),
        (1.0, (0.5, 0.0, 0.1), np.full((3, 3), np.nan)),
        (1.0, (0.5, 0.0, 0.1), -np.eye(3)),
        (0.5, (0.5, 0.0, 0.1), None),  # before the track's time
    ],
)
def test_bad_measurements_are_invalid_not_exceptions(time_s: float, p: tuple[float, ...], R: FloatArray | None) -> None:
    tracker = ObjectTracker("far")
    tracker.update(0.9, np.array([0.5, 0.0, 0.1]))
    before = tracker.estimate()
    result = tracker.update(time_s, np.array(p), R)
    assert result.outcome is UpdateOutcome.INVALID and not result.used
    after = tracker.estimate()
    assert before is not None and after is not None
    np.testing.assert_array_equal(after.p_base_m, before.p_base_m)


def test_rejected_triangulation_is_not_fused() -> None:
    tracker = ObjectTracker("far")
    rejected = TriangulationResult(np.full(3, np.nan), False, Rejection.RAY_GAP, time_s=0.0)
    assert tracker.update_from_triangulation(rejected).outcome is UpdateOutcome.NOT_TRIANGULATED
    assert tracker.estimate() is None and tracker.counters.not_triangulated == 1


def test_reset_and_independent_plane_tracks() -> None:
    trackers = PlaneTrackers.create()
    trackers.far.update(0.0, np.array([0.6, 0.0, 0.1]))
    assert trackers.far.started and not trackers.near.started
    trackers.near.update(0.0, np.array([0.58, 0.0, 0.14]))
    far, near = trackers.far.estimate(), trackers.near.estimate()
    assert far is not None and near is not None and not np.allclose(far.p_base_m, near.p_base_m)
    trackers.reset()
    assert trackers.far.estimate() is None and trackers.near.estimate() is None
    assert trackers.far.counters.resets == 1


def test_config_is_validated() -> None:
    with pytest.raises(ValueError, match="gate_probability"):
        TrackerConfig(gate_probability=1.0)
    with pytest.raises(ValueError, match="meas_std_m"):
        TrackerConfig(meas_std_m=0.0)
