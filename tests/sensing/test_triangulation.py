"""Two-view triangulation in the sim rig's geometry (true calibration, 1 px box noise),
its quality gates, and the timestamp matcher."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import pytest

from pbhw.control.kinematics import ArmKinematics
from pbhw.control.workspace import R_O_EE_DOWN
from pbhw.franka_constants import Q_READY_RAD
from pbhw.rig import resolve_config
from pbhw.samples import CameraIntrinsics, FloatArray
from pbhw.sensing.camera_view import CameraView
from pbhw.sensing.time_matching import default_match_tolerance_s, match_by_time
from pbhw.sensing.triangulation import BoxCentre, Rejection, TwoViewTriangulator, triangulate
from pbhw.sim.ground_truth_calibration import write_ground_truth_calibrations
from pbhw.sim.world import SimWorld

SIGMA_PX = 1.0  # box-centre noise, std per pixel coordinate
OBJECT_REGION_M = (np.array([0.40, -0.20, 0.00]), np.array([0.75, 0.20, 0.30]))  # around the task object


@pytest.fixture(scope="module")
def triangulator(kinematics: ArmKinematics, tmp_path_factory: pytest.TempPathFactory) -> TwoViewTriangulator:
    config = resolve_config("sim")
    world = SimWorld(config)
    paths = write_ground_truth_calibrations(tmp_path_factory.mktemp("calib"), world.model, config)
    return TwoViewTriangulator.from_files(
        paths["finger_camera"],
        paths["fixed_camera"],
        kinematics,
        rig=config.kind,
        finger_size_px=(config.finger_camera.width_px, config.finger_camera.height_px),
        fixed_size_px=(config.fixed_camera.width_px, config.fixed_camera.height_px),
    )


def look_at(kin: ArmKinematics, tip_m: tuple[float, float, float], target_m: FloatArray) -> FloatArray:
    """Joint positions putting the fingertip at ``tip_m`` with the finger (optical) axis on
    ``target_m``."""
    tip = np.asarray(tip_m, dtype=float)
    z = np.asarray(target_m, dtype=float) - tip
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    return kin.inverse_kinematics(tip, np.column_stack((x, np.cross(z, x), z)), Q_READY_RAD, q_posture=Q_READY_RAD)


def in_image(uv: FloatArray, k: CameraIntrinsics, margin_px: float = 2.0) -> bool:
    return bool(margin_px <= uv[0] <= k.width_px - 1 - margin_px and margin_px <= uv[1] <= k.height_px - 1 - margin_px)


@dataclass
class Scene:
    """True points seen by both cameras at one arm pose."""

    q: FloatArray
    finger: CameraView
    points_base_m: list[FloatArray]


def sample_scene(
    tri: TwoViewTriangulator,
    q: FloatArray,
    box_m: tuple[FloatArray, FloatArray],
    rng: np.random.Generator,
    n: int,
    fixed_range_m: tuple[float, float] = (0.0, math.inf),
) -> Scene:
    """``n`` points uniform in ``box_m``, in both images, 0.3-0.8 m from the finger camera and
    within ``fixed_range_m`` of the fixed camera."""
    finger, fixed = tri.finger_view(q), tri.fixed_view
    points: list[FloatArray] = []
    for _ in range(200 * n):
        p = rng.uniform(*box_m)
        d_finger = float(np.linalg.norm(p - finger.center_base_m))
        d_fixed = float(np.linalg.norm(p - fixed.center_base_m))
        if not (0.3 <= d_finger <= 0.8 and fixed_range_m[0] <= d_fixed <= fixed_range_m[1]):
            continue
        if min(finger.depth_m(p), fixed.depth_m(p)) <= 0.0:
            continue
        if in_image(finger.project_px(p)[0], finger.intrinsics) and in_image(fixed.project_px(p)[0], fixed.intrinsics):
            points.append(p)
            if len(points) == n:
                break
    assert len(points) == n, f"only {len(points)} points seen by both cameras at this pose"
    return Scene(q, finger, points)


def sample_frustum_scene(
    tri: TwoViewTriangulator,
    q: FloatArray,
    rng: np.random.Generator,
    n: int,
    fixed_range_m: tuple[float, float] = (0.3, 0.8),
) -> Scene:
    """``n`` points in the finger image at a depth uniform in 0.3-0.8 m (every distance band
    equally represented), above the table, in the fixed image within ``fixed_range_m``."""
    finger, fixed = tri.finger_view(q), tri.fixed_view
    K = finger.intrinsics.K
    points: list[FloatArray] = []
    for _ in range(200 * n):
        z = rng.uniform(0.3, 0.8)
        u, v = rng.uniform(2.0, finger.intrinsics.width_px - 3.0), rng.uniform(2.0, finger.intrinsics.height_px - 3.0)
        p_optical = np.array([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z])
        p = finger.T_base_optical[:3, :3] @ p_optical + finger.T_base_optical[:3, 3]
        d_fixed = float(np.linalg.norm(p - fixed.center_base_m))
        if p[2] < 0.0 or not fixed_range_m[0] <= d_fixed <= fixed_range_m[1] or fixed.depth_m(p) <= 0.0:
            continue
        if in_image(fixed.project_px(p)[0], fixed.intrinsics):
            points.append(p)
            if len(points) == n:
                break
    assert len(points) == n, f"only {len(points)} points seen by both cameras at this pose"
    return Scene(q, finger, points)


def noisy_errors(
    tri: TwoViewTriangulator, scenes: list[Scene], rng: np.random.Generator, sigma_px: float = SIGMA_PX
) -> tuple[FloatArray, FloatArray, int]:
    """3-D errors [m], first-order predicted variances (trace) [m^2], rejected count."""
    errors, predicted, rejected = [], [], 0
    for scene in scenes:
        for p in scene.points_base_m:
            uv_a = scene.finger.project_px(p)[0] + rng.normal(0.0, sigma_px, 2)
            uv_b = tri.fixed_view.project_px(p)[0] + rng.normal(0.0, sigma_px, 2)
            result = tri.triangulate(uv_a, scene.q, uv_b)
            rejected += not result.accepted
            errors.append(np.linalg.norm(result.p_base_m - p))
            predicted.append(np.trace(result.covariance_m2(sigma_px)))
    return np.array(errors), np.array(predicted), rejected


# Fingertip positions, finger down, above the task object (approach poses).
APPROACH_TIPS_M = ((0.45, 0.0, 0.55), (0.55, -0.1, 0.50), (0.60, 0.1, 0.45), (0.50, 0.15, 0.50), (0.58, 0.0, 0.60))
# Fingertip positions and look-at targets placing points 0.3-0.8 m from *both* cameras.
LOOK_AT_M = (
    ((0.45, -0.30, 0.55), (0.85, -0.30, 0.35)),
    ((0.50, 0.00, 0.60), (0.85, -0.25, 0.30)),
    ((0.55, -0.45, 0.50), (0.90, -0.20, 0.30)),
    ((0.40, -0.10, 0.45), (0.80, -0.35, 0.25)),
    ((0.60, 0.10, 0.50), (0.90, -0.30, 0.40)),
)


@pytest.fixture(scope="module")
def near_scenes(triangulator: TwoViewTriangulator) -> list[Scene]:
    rng = np.random.default_rng(11)
    scenes = []
    for tip, target in LOOK_AT_M:
        q = look_at(triangulator.kinematics, tip, np.array(target))
        scenes.append(sample_frustum_scene(triangulator, q, rng, 200))
    return scenes


@pytest.fixture(scope="module")
def object_scenes(triangulator: TwoViewTriangulator) -> list[Scene]:
    rng = np.random.default_rng(12)
    kin = triangulator.kinematics
    return [
        sample_scene(
            triangulator, kin.inverse_kinematics(np.array(tip), R_O_EE_DOWN, Q_READY_RAD), OBJECT_REGION_M, rng, 200
        )
        for tip in APPROACH_TIPS_M
    ]


# -- accuracy -------------------------------------------------------------------------------
def test_noise_free_is_exact(triangulator: TwoViewTriangulator, object_scenes: list[Scene]) -> None:
    for scene in object_scenes:
        for p in scene.points_base_m[:20]:
            uv_a, uv_b = scene.finger.project_px(p)[0], triangulator.fixed_view.project_px(p)[0]
            r = triangulator.triangulate(uv_a, scene.q, uv_b, time_s=1.5)
            assert r.accepted and r.reason is Rejection.NONE and r.time_s == 1.5
            np.testing.assert_allclose(r.p_base_m, p, atol=1e-9)
            assert r.ray_gap_m < 1e-9 and r.max_reprojection_px < 1e-6
            assert r.depth_a_m > 0.1 and r.depth_b_m > 0.3 and r.ray_angle_deg > 10.0


def test_median_error_within_5mm_at_0p3_to_0p8m_from_both_cameras(
    triangulator: TwoViewTriangulator, near_scenes: list[Scene]
) -> None:
    errors, _, rejected = noisy_errors(triangulator, near_scenes, np.random.default_rng(21))
    median_mm = 1e3 * float(np.median(errors))
    print(f"median 3-D error, 0.3-0.8 m from both cameras, 1 px noise: {median_mm:.2f} mm (n={errors.size})")
    assert median_mm <= 5.0
    assert rejected <= 0.02 * errors.size  # true pairs pass the gates


def test_object_region_error_is_resolution_limited(
    triangulator: TwoViewTriangulator, object_scenes: list[Scene]
) -> None:
    """Around the task object the fixed camera is 0.65-1.4 m away: the error is what the
    first-order covariance predicts for 1 px at 320x240, i.e. the estimator is efficient."""
    errors, predicted_var, rejected = noisy_errors(triangulator, object_scenes, np.random.default_rng(22))
    rms_ratio = math.sqrt(float(np.mean(errors**2)) / float(np.mean(predicted_var)))
    median_mm = 1e3 * float(np.median(errors))
    print(f"median 3-D error, object region, 1 px noise: {median_mm:.2f} mm; rms / predicted {rms_ratio:.3f}")
    assert 0.85 <= rms_ratio <= 1.15
    assert median_mm <= 7.5
    assert rejected <= 0.02 * errors.size


def test_distortion_is_undistorted(triangulator: TwoViewTriangulator, object_scenes: list[Scene]) -> None:
    scene = object_scenes[0]
    dist = np.array([-0.12, 0.03, 0.001, -0.0005, 0.0])
    k_a, k_b = scene.finger.intrinsics, triangulator.fixed_view.intrinsics
    view_a = CameraView(CameraIntrinsics(k_a.width_px, k_a.height_px, k_a.K, dist), scene.finger.T_base_optical)
    view_b = CameraView(
        CameraIntrinsics(k_b.width_px, k_b.height_px, k_b.K, -dist), triangulator.fixed_view.T_base_optical
    )
    for p in scene.points_base_m[:20]:
        r = triangulate(view_a, view_a.project_px(p)[0], view_b, view_b.project_px(p)[0])
        assert r.accepted
        np.testing.assert_allclose(r.p_base_m, p, atol=1e-6)


def test_projection_matrix_agrees_with_project(triangulator: TwoViewTriangulator, object_scenes: list[Scene]) -> None:
    scene = object_scenes[1]
    P = scene.finger.projection_matrix_px()
    for p in scene.points_base_m[:5]:
        uvw = P @ np.append(p, 1.0)
        np.testing.assert_allclose(uvw[:2] / uvw[2], scene.finger.project_px(p)[0], atol=1e-9)


# -- gates ----------------------------------------------------------------------------------
def test_mismatched_pair_is_rejected(triangulator: TwoViewTriangulator, object_scenes: list[Scene]) -> None:
    """The fixed camera sees another object 5 cm away, off the epipolar plane."""
    rng = np.random.default_rng(31)
    fixed = triangulator.fixed_view
    for scene in object_scenes:
        for p in scene.points_base_m[:20]:
            normal = np.cross(fixed.center_base_m - scene.finger.center_base_m, p - scene.finger.center_base_m)
            other = p + 0.05 * normal / np.linalg.norm(normal)
            uv_a = scene.finger.project_px(p)[0] + rng.normal(0.0, SIGMA_PX, 2)
            uv_b = fixed.project_px(other)[0] + rng.normal(0.0, SIGMA_PX, 2)
            r = triangulator.triangulate(uv_a, scene.q, uv_b)
            assert not r.accepted
            assert Rejection.RAY_GAP in r.failed_gates and Rejection.REPROJECTION in r.failed_gates
            assert r.ray_gap_m > 0.03


def test_random_mismatches_are_mostly_rejected(triangulator: TwoViewTriangulator, object_scenes: list[Scene]) -> None:
    """Another object 10 cm away in a random direction: rejected unless the offset happens to
    lie near the epipolar plane (undetectable from two views)."""
    rng = np.random.default_rng(32)
    fixed, outcomes = triangulator.fixed_view, []
    for scene in object_scenes:
        for p in scene.points_base_m[:40]:
            offset = rng.normal(size=3)
            other = p + 0.10 * offset / np.linalg.norm(offset)
            r = triangulator.triangulate(scene.finger.project_px(p)[0], scene.q, fixed.project_px(other)[0])
            outcomes.append(r.accepted)
    assert np.mean(outcomes) < 0.2


def test_point_behind_a_camera_is_rejected(triangulator: TwoViewTriangulator, object_scenes: list[Scene]) -> None:
    scene = object_scenes[0]
    T = scene.finger.T_base_optical
    p = T[:3, 3] - 0.4 * T[:3, 2] + 0.05 * T[:3, 0]  # 0.4 m behind the finger camera
    assert scene.finger.depth_m(p) < 0.0 < triangulator.fixed_view.depth_m(p)
    r = triangulator.triangulate(scene.finger.project_px(p)[0], scene.q, triangulator.fixed_view.project_px(p)[0])
    assert not r.accepted and r.reason is Rejection.BEHIND_CAMERA
    assert r.depth_a_m < 0.0


def test_near_parallel_rays_are_rejected(triangulator: TwoViewTriangulator) -> None:
    k = triangulator.fixed_view.intrinsics
    T_b = np.eye(4)
    T_b[0, 3] = 0.01  # 1 cm baseline, same orientation
    view_a, view_b = CameraView(k, np.eye(4)), CameraView(k, T_b)
    p = np.array([0.0, 0.0, 1.0])
    r = triangulate(view_a, view_a.project_px(p)[0], view_b, view_b.project_px(p)[0])
    assert not r.accepted and r.reason is Rejection.RAY_ANGLE and r.ray_angle_deg < 1.0


@pytest.mark.parametrize(
    ("uv_a", "q", "uv_b"),
    [
        ((np.nan, 100.0), Q_READY_RAD, (100.0, 100.0)),
        ((100.0, 100.0), Q_READY_RAD, (np.inf, 100.0)),
        ((100.0, 100.0), np.full(7, np.nan), (100.0, 100.0)),
        ((100.0, 100.0), np.zeros(6), (100.0, 100.0)),
        ((100.0,), Q_READY_RAD, (100.0, 100.0)),
    ],
)
def test_bad_input_is_a_defined_rejection(
    triangulator: TwoViewTriangulator, uv_a: tuple[float, ...], q: FloatArray, uv_b: tuple[float, ...]
) -> None:
    r = triangulator.triangulate(np.array(uv_a), q, np.array(uv_b))
    assert not r.accepted and r.reason is Rejection.INVALID_INPUT
    assert np.isnan(r.p_base_m).all()


def test_pair_without_joint_positions_is_rejected(triangulator: TwoViewTriangulator) -> None:
    r = triangulator.triangulate_pair(BoxCentre(0.1, np.array([100.0, 100.0])), BoxCentre(0.1, np.array([1.0, 2.0])))
    assert not r.accepted and r.reason is Rejection.INVALID_INPUT


def test_matched_pair_triangulates(triangulator: TwoViewTriangulator, object_scenes: list[Scene]) -> None:
    scene = object_scenes[2]
    p = scene.points_base_m[0]
    finger = BoxCentre(2.0, scene.finger.project_px(p)[0], scene.q)
    fixed = BoxCentre(2.004, triangulator.fixed_view.project_px(p)[0])
    match = match_by_time([finger], [fixed], default_match_tolerance_s(33.0))
    r = triangulator.triangulate_pair(match.pairs[0].finger, match.pairs[0].fixed)
    assert r.accepted and r.time_s == 2.0
    np.testing.assert_allclose(r.p_base_m, p, atol=1e-9)


# -- timestamp matching ---------------------------------------------------------------------
@dataclass(frozen=True)
class Obs:
    time: float
    name: str


def test_default_tolerance_is_half_a_frame() -> None:
    assert default_match_tolerance_s(33.0) == pytest.approx(0.5 / 33.0)
    with pytest.raises(ValueError):
        default_match_tolerance_s(0.0)


def test_matcher_pairs_closest_within_tolerance_and_reports_the_rest() -> None:
    period = 1.0 / 33.0
    rng = np.random.default_rng(41)
    finger = [Obs(k * period + rng.uniform(-1e-3, 1e-3), f"a{k}") for k in range(30)]
    fixed = [Obs(k * period + 0.004 + rng.uniform(-1e-3, 1e-3), f"b{k}") for k in range(30) if k not in (5, 17)]
    fixed.append(Obs(100.0, "far_away"))
    result = match_by_time(finger, fixed, default_match_tolerance_s(33.0))
    assert [(m.finger.name[1:], m.fixed.name[1:]) for m in result.pairs] == [
        (str(k), str(k)) for k in range(30) if k not in (5, 17)
    ]
    assert all(abs(m.dt_s - 0.004) < 2.5e-3 for m in result.pairs)
    assert [o.name for o in result.unmatched_finger] == ["a5", "a17"]
    assert [o.name for o in result.unmatched_fixed] == ["far_away"]


def test_matcher_is_one_to_one_and_handles_bad_times() -> None:
    finger = [Obs(1.000, "a0"), Obs(1.004, "a1"), Obs(math.nan, "bad")]
    fixed = [Obs(1.003, "b0")]
    result = match_by_time(finger, fixed, 0.01)
    assert [(m.finger.name, m.fixed.name) for m in result.pairs] == [("a1", "b0")]
    assert [o.name for o in result.unmatched_finger] == ["a0", "bad"]
    host = match_by_time(finger[:1], fixed, 0.01, time_of_finger=lambda o: o.time + 0.5)
    assert host.pairs == [] and len(host.unmatched_fixed) == 1
    assert match_by_time([], [], 0.01).pairs == []


def test_projection_model_is_opencvs() -> None:
    K = np.array([[300.0, 0.0, 160.0], [0.0, 310.0, 120.0], [0.0, 0.0, 1.0]])
    dist = np.array([-0.2, 0.05, 0.002, -0.001, 0.01])
    rvec = np.array([0.3, -0.2, 0.1])
    R, _ = cv2.Rodrigues(rvec)
    t = np.array([0.05, -0.02, 0.4])
    T_optical_base = np.eye(4)
    T_optical_base[:3, :3], T_optical_base[:3, 3] = R, t
    view = CameraView(CameraIntrinsics(320, 240, K, dist), np.linalg.inv(T_optical_base))
    p = np.random.default_rng(61).uniform(-0.1, 0.1, (20, 3))
    expected, _ = cv2.projectPoints(p, rvec, t, K, dist)
    np.testing.assert_allclose(view.project_px(p), expected.reshape(-1, 2), atol=1e-6)
