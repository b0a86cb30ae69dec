"""Two-view triangulation of the object's 3-D position [m, base frame "O"] from box centres
[px, OpenCV pixel-centre coordinates], with quality gates.

A :class:`~pbhw.sensing.camera_view.CameraView` is one camera at one instant (its intrinsics
and the pose of its OpenCV optical frame, :mod:`pbhw.sensing.camera_view`). :func:`triangulate`
undistorts both centres, triangulates linearly (``cv2.triangulatePoints``), refines on the pixel
reprojection error and gates the point (depth in both views, ray angle, ray gap [m],
reprojection error [px]); it always returns a :class:`TriangulationResult` (``accepted=False``
with a :class:`Rejection` reason on bad input or degenerate geometry), with a first-order
covariance per 1 px² of box-centre noise. Views are paired by timestamp with
:func:`~pbhw.sensing.time_matching.match_by_time`.

The pipeline in full and its limits: docs/triangulation.md.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

import cv2
import numpy as np

from pbhw.calibration.calibration_file import CameraCalibration
from pbhw.control.kinematics import ArmKinematics
from pbhw.errors import CalibrationError
from pbhw.franka_constants import FLANGE_SITE
from pbhw.samples import FloatArray
from pbhw.sensing.camera_view import (
    CameraView,
    finger_camera_view,
    fixed_camera_view,
    load_camera_calibration,
    undistort_normalized,
)

# -- triangulation ----------------------------------------------------------------------------


class Rejection(StrEnum):
    """Why a pair was rejected (``NONE``: accepted)."""

    NONE = "none"
    INVALID_INPUT = "invalid_input"  # NaN/Inf or a malformed pixel, pose or joint vector
    DEGENERATE = "degenerate"  # the homogeneous point is at infinity (parallel rays)
    BEHIND_CAMERA = "behind_camera"  # depth below the minimum in either camera
    RAY_ANGLE = "ray_angle"  # viewing rays too close to parallel: depth ill-conditioned
    RAY_GAP = "ray_gap"  # the viewing rays miss each other: not the same point
    REPROJECTION = "reprojection"  # the point does not reproject onto both box centres


@dataclass(frozen=True, slots=True)
class TriangulationGates:
    """Quality gates of a triangulated pair; a pair passes when every figure is within.

    Attributes:
        max_ray_gap_m: Largest closest distance between the two viewing rays, [m].
        max_reprojection_px: Largest reprojection error in each view, [px].
        min_depth_m: Smallest depth (optical z) of the point in each camera, [m].
        min_ray_angle_deg: Smallest angle between the two viewing rays, [deg].
    """

    max_ray_gap_m: float = 0.02
    max_reprojection_px: float = 4.0
    min_depth_m: float = 0.01
    min_ray_angle_deg: float = 3.0


_NAN3 = np.full(3, np.nan)


@dataclass(frozen=True, slots=True)
class TriangulationResult:
    """One triangulated pair. View "a" is the first view (the finger camera in
    :class:`TwoViewTriangulator`), view "b" the second (the fixed camera).

    Attributes:
        p_base_m: The point in the base frame (3,), [m]; NaN when it could not be computed.
        accepted: Whether every gate passed.
        reason: The first failed gate (``Rejection.NONE`` when accepted).
        failed_gates: Every failed gate, in check order.
        ray_gap_m: Closest distance between the two viewing rays, [m].
        reprojection_a_px, reprojection_b_px: Reprojection error in each view, [px].
        depth_a_m, depth_b_m: Depth (optical z) of the point in each camera, [m].
        ray_angle_deg: Angle between the two viewing rays, [deg].
        cov_per_px2_m2: First-order covariance (3, 3) of ``p_base_m`` per 1 px^2 of isotropic
            box-centre noise in both views, [m^2/px^2] (inf when undetermined).
        time_s: Timestamp of the pair (the finger view's, when known), [s].
    """

    p_base_m: FloatArray
    accepted: bool
    reason: Rejection
    failed_gates: tuple[Rejection, ...] = ()
    ray_gap_m: float = math.nan
    reprojection_a_px: float = math.nan
    reprojection_b_px: float = math.nan
    depth_a_m: float = math.nan
    depth_b_m: float = math.nan
    ray_angle_deg: float = math.nan
    cov_per_px2_m2: FloatArray = field(default_factory=lambda: np.full((3, 3), np.inf))
    time_s: float | None = None

    @property
    def max_reprojection_px(self) -> float:
        """The larger reprojection error of the two views, [px]."""
        return max(self.reprojection_a_px, self.reprojection_b_px)

    def covariance_m2(self, sigma_px: float) -> FloatArray:
        """Covariance (3, 3) of ``p_base_m`` for box-centre noise of ``sigma_px`` [px] (std
        per pixel coordinate), [m^2]."""
        return self.cov_per_px2_m2 * float(sigma_px) ** 2


def _rejected(reason: Rejection, time_s: float | None) -> TriangulationResult:
    return TriangulationResult(
        p_base_m=_NAN3.copy(), accepted=False, reason=reason, failed_gates=(reason,), time_s=time_s
    )


def _valid_pose(T: FloatArray) -> bool:
    return T.shape == (4, 4) and bool(np.isfinite(T).all())


def _ray_gap_and_angle(c_a: FloatArray, d_a: FloatArray, c_b: FloatArray, d_b: FloatArray) -> tuple[float, float]:
    """Closest distance [m] between the lines ``c_a + s d_a`` and ``c_b + t d_b`` (unit
    directions) and the angle between them [deg]."""
    n = np.cross(d_a, d_b)
    sin_angle = float(np.linalg.norm(n))
    angle_deg = math.degrees(math.atan2(sin_angle, float(d_a @ d_b)))
    baseline = c_b - c_a
    if sin_angle < 1e-12:  # parallel: distance of c_b from line a
        gap = float(np.linalg.norm(baseline - (baseline @ d_a) * d_a))
    else:
        gap = abs(float(baseline @ n)) / sin_angle
    return gap, angle_deg


def _projection_jacobian_px(view: CameraView, p_base_m: FloatArray) -> FloatArray:
    """d(u, v)/d(p_base) (2, 3) of the pinhole projection (distortion neglected)."""
    T = view.T_optical_base
    x, y, z = T[:3, :3] @ p_base_m + T[:3, 3]
    K = view.intrinsics.K
    fx, fy, skew = float(K[0, 0]), float(K[1, 1]), float(K[0, 1])
    d_norm = np.array([[1.0 / z, 0.0, -x / z**2], [0.0, 1.0 / z, -y / z**2]])
    d_px = np.array([[fx, skew], [0.0, fy]]) @ d_norm
    return d_px @ T[:3, :3]


def _pinhole_residual_px(views: Sequence[CameraView], xys: Sequence[FloatArray], p_base_m: FloatArray) -> FloatArray:
    res = []
    for view, xy in zip(views, xys, strict=True):
        T = view.T_optical_base
        x = T[:3, :3] @ p_base_m + T[:3, 3]
        K = view.intrinsics.K
        res.append(K[:2, :2] @ (xy - x[:2] / x[2]))
    return np.concatenate(res)


def _refine_px(
    p_base_m: FloatArray, views: Sequence[CameraView], xys: Sequence[FloatArray], iterations: int
) -> FloatArray:
    """Gauss-Newton on the undistorted pixel reprojection error; keeps the start point if a
    step does not lower the error (or the point is behind a camera)."""
    p = p_base_m
    cost = float(np.sum(_pinhole_residual_px(views, xys, p) ** 2))
    for _ in range(iterations):
        if min(v.depth_m(p) for v in views) <= 0.0:
            break
        J = np.vstack([_projection_jacobian_px(v, p) for v in views])
        step, *_ = np.linalg.lstsq(J, _pinhole_residual_px(views, xys, p), rcond=None)
        p_new = p + step
        if not np.isfinite(p_new).all() or min(v.depth_m(p_new) for v in views) <= 0.0:
            break
        cost_new = float(np.sum(_pinhole_residual_px(views, xys, p_new) ** 2))
        if cost_new > cost:
            break
        p, cost = p_new, cost_new
    return p


def _dlt_point(view_a: CameraView, xy_a: FloatArray, view_b: CameraView, xy_b: FloatArray) -> FloatArray | None:
    """The linear (DLT, ``cv2.triangulatePoints``) point (3,) [m, base frame] of the normalized,
    undistorted image points ``xy_a``, ``xy_b`` (2,); None when it is at infinity (parallel
    rays) or not finite."""
    P_a = np.ascontiguousarray(view_a.T_optical_base[:3])
    P_b = np.ascontiguousarray(view_b.T_optical_base[:3])
    X_h: FloatArray = np.asarray(
        cv2.triangulatePoints(P_a, P_b, xy_a.reshape(2, 1), xy_b.reshape(2, 1)), dtype=np.float64
    ).reshape(4)
    w = float(X_h[3])
    if not np.isfinite(X_h).all() or abs(w) < 1e-12 * max(1.0, float(np.abs(X_h[:3]).max())):
        return None
    p_base_m: FloatArray = X_h[:3] / w
    return p_base_m


def _viewing_ray_gap_and_angle(
    view_a: CameraView, xy_a: FloatArray, view_b: CameraView, xy_b: FloatArray
) -> tuple[float, float]:
    """Ray gap [m] and ray angle [deg] of the two viewing rays (in the base frame) through the
    normalized, undistorted image points ``xy_a``, ``xy_b`` (2,)."""
    R_a, R_b = view_a.T_base_optical[:3, :3], view_b.T_base_optical[:3, :3]
    d_a = R_a @ np.array([xy_a[0], xy_a[1], 1.0])
    d_b = R_b @ np.array([xy_b[0], xy_b[1], 1.0])
    return _ray_gap_and_angle(
        view_a.center_base_m, d_a / np.linalg.norm(d_a), view_b.center_base_m, d_b / np.linalg.norm(d_b)
    )


def _covariance_per_px2(view_a: CameraView, view_b: CameraView, p_base_m: FloatArray, min_depth_m: float) -> FloatArray:
    """First-order covariance (3, 3) of ``p_base_m`` per 1 px^2 of box-centre noise in both
    views, [m^2/px^2]: ``(J^T J)^-1``; inf when the point is not in front of both cameras
    (``min_depth_m`` <= 0) or ``J^T J`` is ill-conditioned."""
    cov = np.full((3, 3), np.inf)
    if min_depth_m > 0.0:
        J = np.vstack((_projection_jacobian_px(view_a, p_base_m), _projection_jacobian_px(view_b, p_base_m)))
        JtJ = J.T @ J
        if np.linalg.cond(JtJ) < 1e12:
            cov = np.linalg.inv(JtJ)
    return cov


def _failed_gates(
    gates: TriangulationGates, min_depth_m: float, ray_angle_deg: float, ray_gap_m: float, max_reprojection_px: float
) -> list[Rejection]:
    """The gates a point fails, in check order: depth [m], ray angle [deg], ray gap [m],
    reprojection error [px] (the larger of the two views; NaN fails)."""
    failed: list[Rejection] = []
    if min_depth_m < gates.min_depth_m:
        failed.append(Rejection.BEHIND_CAMERA)
    if ray_angle_deg < gates.min_ray_angle_deg:
        failed.append(Rejection.RAY_ANGLE)
    if ray_gap_m > gates.max_ray_gap_m:
        failed.append(Rejection.RAY_GAP)
    if not max_reprojection_px <= gates.max_reprojection_px:
        failed.append(Rejection.REPROJECTION)
    return failed


def triangulate(
    view_a: CameraView,
    uv_a_px: FloatArray,
    view_b: CameraView,
    uv_b_px: FloatArray,
    gates: TriangulationGates | None = None,
    *,
    time_s: float | None = None,
    refine_iterations: int = 3,
) -> TriangulationResult:
    """Triangulate the point seen at pixel ``uv_a_px`` (2,) in ``view_a`` and ``uv_b_px`` (2,)
    in ``view_b`` and check it against ``gates``. Never raises on bad input.

    ``cv2.triangulatePoints`` (linear, DLT) gives the point; ``refine_iterations``
    Gauss-Newton steps on the (undistorted) pixel reprojection error of both views then move
    it to the least-squares point in pixels (0: DLT only)."""
    gates = gates or TriangulationGates()
    try:
        uv_a = np.asarray(uv_a_px, dtype=float).reshape(2)
        uv_b = np.asarray(uv_b_px, dtype=float).reshape(2)
    except (TypeError, ValueError):
        return _rejected(Rejection.INVALID_INPUT, time_s)
    if not (np.isfinite(uv_a).all() and np.isfinite(uv_b).all()):
        return _rejected(Rejection.INVALID_INPUT, time_s)
    if not (_valid_pose(view_a.T_base_optical) and _valid_pose(view_b.T_base_optical)):
        return _rejected(Rejection.INVALID_INPUT, time_s)

    xy_a = undistort_normalized(uv_a, view_a.intrinsics)[0]
    xy_b = undistort_normalized(uv_b, view_b.intrinsics)[0]
    p_base_m = _dlt_point(view_a, xy_a, view_b, xy_b)
    if p_base_m is None:
        return _rejected(Rejection.DEGENERATE, time_s)
    if refine_iterations > 0:
        p_base_m = _refine_px(p_base_m, (view_a, view_b), (xy_a, xy_b), refine_iterations)

    ray_gap_m, ray_angle_deg = _viewing_ray_gap_and_angle(view_a, xy_a, view_b, xy_b)
    depth_a_m, depth_b_m = view_a.depth_m(p_base_m), view_b.depth_m(p_base_m)
    reproj_a = float(np.linalg.norm(view_a.project_px(p_base_m)[0] - uv_a))
    reproj_b = float(np.linalg.norm(view_b.project_px(p_base_m)[0] - uv_b))
    cov = _covariance_per_px2(view_a, view_b, p_base_m, min(depth_a_m, depth_b_m))
    failed = _failed_gates(gates, min(depth_a_m, depth_b_m), ray_angle_deg, ray_gap_m, max(reproj_a, reproj_b))
    return TriangulationResult(
        p_base_m=p_base_m,
        accepted=not failed,
        reason=failed[0] if failed else Rejection.NONE,
        failed_gates=tuple(failed),
        ray_gap_m=ray_gap_m,
        reprojection_a_px=reproj_a,
        reprojection_b_px=reproj_b,
        depth_a_m=depth_a_m,
        depth_b_m=depth_b_m,
        ray_angle_deg=ray_angle_deg,
        cov_per_px2_m2=cov,
        time_s=time_s,
    )


# -- the rig's two views ----------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class BoxCentre:
    """A box centre seen by one camera.

    Attributes:
        time: Exposure time of the frame, [s].
        uv_px: Box centre (2,) in (distorted) pixel coordinates, [px].
        q_rad: Arm joint positions at the exposure (7,), [rad]; needed for the finger camera.
    """

    time: float
    uv_px: FloatArray
    q_rad: FloatArray | None = None


class TwoViewTriangulator:
    """Triangulates box centres of the finger camera (view "a", moving with the arm) and the
    fixed camera (view "b").

    Args:
        finger: The finger camera's calibration (mount ``"flange"``: T_flange_optical).
        fixed: The fixed camera's calibration (mount ``"base"``: T_base_optical).
        kinematics: Forward kinematics of the arm (the flange frame).
        gates: Quality gates.
        flange_frame: Name of the flange frame in ``kinematics``.
        refine_iterations: Gauss-Newton steps after the DLT (see :func:`triangulate`).
    """

    def __init__(
        self,
        finger: CameraCalibration,
        fixed: CameraCalibration,
        kinematics: ArmKinematics,
        gates: TriangulationGates | None = None,
        flange_frame: str = FLANGE_SITE,
        refine_iterations: int = 3,
    ) -> None:
        if finger.mount != "flange":
            raise CalibrationError(f"finger camera calibration: mount {finger.mount!r}, expected 'flange'")
        self.finger = finger
        self.fixed_view = fixed_camera_view(fixed)
        self.kinematics = kinematics
        self.gates = gates or TriangulationGates()
        self.flange_frame = flange_frame
        self.refine_iterations = refine_iterations
        kinematics.frame_id(flange_frame)  # fail at construction, not in the loop

    @classmethod
    def from_files(
        cls,
        finger_path: str | Path,
        fixed_path: str | Path,
        kinematics: ArmKinematics,
        *,
        rig: str | None = None,
        finger_size_px: tuple[int, int] | None = None,
        fixed_size_px: tuple[int, int] | None = None,
        gates: TriangulationGates | None = None,
        finger_device: str = "finger_camera",
        fixed_device: str = "fixed_camera",
    ) -> TwoViewTriangulator:
        """Load both calibrations (checked: CalibrationError at load, never in the loop).
        ``*_size_px`` are (width, height) the cameras are configured for."""
        fw, fh = finger_size_px or (None, None)
        xw, xh = fixed_size_px or (None, None)
        finger = load_camera_calibration(finger_path, finger_device, rig=rig, width_px=fw, height_px=fh, mount="flange")
        fixed = load_camera_calibration(fixed_path, fixed_device, rig=rig, width_px=xw, height_px=xh, mount="base")
        return cls(finger, fixed, kinematics, gates)

    def finger_view(self, q_rad: FloatArray) -> CameraView:
        """The finger camera's view at joint positions ``q_rad`` (7,), [rad]."""
        return finger_camera_view(self.kinematics, q_rad, self.finger, self.flange_frame)

    def triangulate(
        self, uv_finger_px: FloatArray, q_rad: FloatArray, uv_fixed_px: FloatArray, *, time_s: float | None = None
    ) -> TriangulationResult:
        """Triangulate a finger-camera box centre seen at joint positions ``q_rad`` with a
        fixed-camera box centre. Never raises on bad input."""
        try:
            q = np.asarray(q_rad, dtype=float)
        except (TypeError, ValueError):
            return _rejected(Rejection.INVALID_INPUT, time_s)
        if q.shape != (self.kinematics.model.nq,) or not np.isfinite(q).all():
            return _rejected(Rejection.INVALID_INPUT, time_s)
        return triangulate(
            self.finger_view(q),
            uv_finger_px,
            self.fixed_view,
            uv_fixed_px,
            self.gates,
            time_s=time_s,
            refine_iterations=self.refine_iterations,
        )

    def triangulate_pair(self, finger: BoxCentre, fixed: BoxCentre) -> TriangulationResult:
        """Triangulate a matched pair (the finger observation must carry ``q_rad``)."""
        if finger.q_rad is None:
            return _rejected(Rejection.INVALID_INPUT, finger.time)
        return self.triangulate(finger.uv_px, finger.q_rad, fixed.uv_px, time_s=finger.time)
