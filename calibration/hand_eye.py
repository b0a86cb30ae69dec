"""Hand-eye calibration: the finger camera on the flange (eye-in-hand) and the fixed camera in
the base frame (eye-to-hand), from flange poses and board poses.

Eye-in-hand (board still, camera on the flange): ``T_base_board = T_base_flange_i @ X @
T_optical_board_i`` for every view i; ``X = T_flange_optical`` from ``cv2.calibrateHandEye``
(gripper = flange, target = board).

Eye-to-hand (camera still, board on the flange): ``T_flange_board = inv(T_base_flange_i) @ Y @
T_optical_board_i``; ``Y = T_base_optical``. It is the same equation with the robot poses
inverted, so ``cv2.calibrateHandEye`` is given ``T_flange_base_i`` as the "gripper to base"
poses and returns ``Y``; ``cv2.calibrateRobotWorldHandEye`` solves it too (camera = camera,
"world" = board, "gripper" = base, "base" = flange), and both are compared.

Every OpenCV method is run; each solution is scored by its consistency over the views: the
spread of the transform that should be the same in every view (``T_base_board`` or
``T_flange_board``), as the RMS distance of its translations from their mean [mm] and the RMS
angle of its rotations from their mean [deg]. The method with the smallest combined score
(mm + deg x 10 mm/deg, i.e. 0.1 deg weighs as 1 mm) is chosen; the comparison is reported. The
chosen solution is then refined by Gauss-Newton on the board corners' reprojection error over
all views (a bundle adjustment of the hand-eye transform, the still transform and, by
default, the camera's fx, fy, cx, cy, k1, k2), which weighs each view by what its image
actually measured rather than by its solvePnP pose. The robot's metric motion between views
constrains the focal length much better than a single view's perspective: in sim the fixed
camera's fx error drops from about 0.4 % (calibrateCamera alone) to below 0.1 %.

Before solving, the flange rotations must turn about non-parallel axes
(:func:`~pbhw.calibration.calibration_poses.require_rotation_diversity`); otherwise a
:class:`~pbhw.errors.CalibrationError` says what motion to add.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pinocchio as pin

from pbhw.calibration.calibration_poses import require_rotation_diversity
from pbhw.calibration.view_collection import BoardView
from pbhw.errors import CalibrationError
from pbhw.samples import CameraIntrinsics, FloatArray

HAND_EYE_METHODS: dict[str, int] = {
    "tsai": cv2.CALIB_HAND_EYE_TSAI,
    "park": cv2.CALIB_HAND_EYE_PARK,
    "horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}
ROBOT_WORLD_METHODS: dict[str, int] = {
    "robot_world_shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH,
    "robot_world_li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI,
}
MM_PER_DEG = 10.0
"""Weight of rotation against translation inconsistency when choosing a method."""
MIN_VIEWS = 6


@dataclass(frozen=True)
class MethodScore:
    """One method's solution and its consistency over the views."""

    T: FloatArray
    spread_mm: float
    spread_deg: float

    @property
    def score(self) -> float:
        return self.spread_mm + MM_PER_DEG * self.spread_deg


@dataclass(frozen=True)
class HandEyeResult:
    """A solved hand-eye problem.

    Attributes:
        T: The solution: ``T_flange_optical`` (eye-in-hand) or ``T_base_optical`` (eye-to-hand), [m].
        T_still: The transform that is the same in every view: ``T_base_board`` (eye-in-hand)
            or ``T_flange_board`` (eye-to-hand), [m].
        method: The chosen OpenCV method (``+refined`` when bundle-adjusted).
        methods: Every method's score, by name.
        spread_mm, spread_deg: The chosen (refined) solution's consistency over the views.
        rms_reprojection_px: RMS reprojection error of the board corners through the solution.
        rotation_axis_spread_deg: How far apart the flange rotation axes are.
        views_used: Number of views.
        intrinsics: The camera model the solution goes with (refined jointly, or as given).
    """

    T: FloatArray
    T_still: FloatArray
    method: str
    methods: dict[str, MethodScore]
    spread_mm: float
    spread_deg: float
    rms_reprojection_px: float
    rotation_axis_spread_deg: float
    views_used: int
    intrinsics: CameraIntrinsics

    def quality(self) -> dict[str, object]:
        return {
            "method": self.method,
            "consistency_mm": self.spread_mm,
            "consistency_deg": self.spread_deg,
            "rms_reprojection_px": self.rms_reprojection_px,
            "rotation_axis_spread_deg": self.rotation_axis_spread_deg,
            "views_used": self.views_used,
            "methods": {
                name: {"consistency_mm": m.spread_mm, "consistency_deg": m.spread_deg}
                for name, m in self.methods.items()
            },
        }


def _Rt(T: FloatArray) -> tuple[FloatArray, FloatArray]:
    return np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3].reshape(3, 1))


def _T(R: FloatArray, t: FloatArray) -> FloatArray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return T


def _inv(T: FloatArray) -> FloatArray:
    return _T(T[:3, :3].T, -T[:3, :3].T @ T[:3, 3])


def mean_pose(Ts: list[FloatArray]) -> FloatArray:
    """The mean of poses: mean translation, rotation projected from the mean matrix (chordal)."""
    M = np.mean([T[:3, :3] for T in Ts], axis=0)
    U, _, Vt = np.linalg.svd(M)
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return _T(R, np.mean([T[:3, 3] for T in Ts], axis=0))


def pose_spread(Ts: list[FloatArray]) -> tuple[FloatArray, float, float]:
    """(mean pose, RMS translation from it [mm], RMS rotation angle from it [deg])."""
    mean = mean_pose(Ts)
    d_mm = [1e3 * float(np.linalg.norm(T[:3, 3] - mean[:3, 3])) for T in Ts]
    d_deg = [float(np.degrees(np.linalg.norm(pin.log3(mean[:3, :3].T @ T[:3, :3])))) for T in Ts]
    return mean, float(np.sqrt(np.mean(np.square(d_mm)))), float(np.sqrt(np.mean(np.square(d_deg))))


def _still_transforms(
    T: FloatArray, T_base_flange: list[FloatArray], T_optical_board: list[FloatArray], eye_in_hand: bool
) -> list[FloatArray]:
    if eye_in_hand:
        return [Tf @ T @ Tb for Tf, Tb in zip(T_base_flange, T_optical_board, strict=True)]
    return [_inv(Tf) @ T @ Tb for Tf, Tb in zip(T_base_flange, T_optical_board, strict=True)]


def _candidates(
    T_base_flange: list[FloatArray], T_optical_board: list[FloatArray], eye_in_hand: bool
) -> dict[str, FloatArray]:
    robot = T_base_flange if eye_in_hand else [_inv(T) for T in T_base_flange]
    R_g, t_g = zip(*(_Rt(T) for T in robot), strict=True)
    R_c, t_c = zip(*(_Rt(T) for T in T_optical_board), strict=True)
    out: dict[str, FloatArray] = {}
    for name, method in HAND_EYE_METHODS.items():
        try:
            R, t = cv2.calibrateHandEye(list(R_g), list(t_g), list(R_c), list(t_c), method=method)
        except cv2.error:
            continue
        if np.isfinite(R).all() and np.isfinite(t).all():
            out[name] = _T(R, t)
    if not eye_in_hand:
        # camera <- board = (camera <- base) (base <- flange) (flange <- board)
        R_b2g, t_b2g = zip(*(_Rt(T) for T in T_base_flange), strict=True)
        for name, method in ROBOT_WORLD_METHODS.items():
            try:
                _R_bw, _t_bw, R_gc, t_gc = cv2.calibrateRobotWorldHandEye(
                    list(R_c), list(t_c), list(R_b2g), list(t_b2g), method=method
                )
            except cv2.error:
                continue
            if np.isfinite(R_gc).all() and np.isfinite(t_gc).all():
                out[name] = _inv(_T(R_gc, t_gc))  # camera <- base, inverted: base <- camera
    return out


def _se3_exp(xi: FloatArray) -> FloatArray:
    return np.asarray(pin.exp6(pin.Motion(xi[:3], xi[3:])).homogeneous)


def _reprojection_residuals(
    T: FloatArray,
    T_still: FloatArray,
    views: list[BoardView],
    T_base_flange: list[FloatArray],
    intrinsics: CameraIntrinsics,
    eye_in_hand: bool,
) -> FloatArray:
    K, dist = np.asarray(intrinsics.K, dtype=float), np.asarray(intrinsics.dist, dtype=float)
    res = []
    for v, Tf in zip(views, T_base_flange, strict=True):
        # board -> camera for this view
        T_opt_board = _inv(Tf @ T) @ T_still if eye_in_hand else _inv(T) @ Tf @ T_still
        rvec = cv2.Rodrigues(T_opt_board[:3, :3])[0]
        proj, _ = cv2.projectPoints(v.detection.board_m, rvec, T_opt_board[:3, 3], K, dist)
        res.append((proj.reshape(-1, 2) - v.detection.image_px).ravel())
    return np.concatenate(res)


def _with_deltas(intrinsics: CameraIntrinsics, d: FloatArray) -> CameraIntrinsics:
    """Intrinsics with (dfx, dfy, dcx, dcy, dk1, dk2) added."""
    K = np.array(intrinsics.K, dtype=float)
    K[0, 0] += d[0]
    K[1, 1] += d[1]
    K[0, 2] += d[2]
    K[1, 2] += d[3]
    dist = np.array(intrinsics.dist, dtype=float)
    dist[0] += d[4]
    dist[1] += d[5]
    return CameraIntrinsics(intrinsics.width_px, intrinsics.height_px, K, dist)


def _refine(
    T: FloatArray,
    T_still: FloatArray,
    views: list[BoardView],
    T_base_flange: list[FloatArray],
    intrinsics: CameraIntrinsics,
    eye_in_hand: bool,
    refine_intrinsics: bool,
    iterations: int = 10,
) -> tuple[FloatArray, FloatArray, CameraIntrinsics, float]:
    """Gauss-Newton on the corners' reprojection error over (T, T_still) and, with
    ``refine_intrinsics``, fx, fy, cx, cy, k1, k2 (right-multiplied SE(3) increments, numerical
    Jacobian). With the robot's metric motion linking the views, this bundle constrains the
    focal length far better than the views' perspective alone. Returns the refined T, T_still,
    intrinsics and RMS [px]."""
    n = 18 if refine_intrinsics else 12
    eps = np.array([1e-6] * 12 + [1e-3] * 4 + [1e-6] * 2)[:n]

    def unpack(x: FloatArray) -> tuple[FloatArray, FloatArray, CameraIntrinsics]:
        k = _with_deltas(intrinsics, x[12:]) if refine_intrinsics else intrinsics
        return T @ _se3_exp(x[:6]), T_still @ _se3_exp(x[6:12]), k

    def residual(x: FloatArray) -> FloatArray:
        return _reprojection_residuals(*unpack(x)[:2], views, T_base_flange, unpack(x)[2], eye_in_hand)

    x = np.zeros(n)
    r = residual(x)
    cost = float(r @ r)
    for _ in range(iterations):
        J = np.empty((r.size, n))
        for k in range(n):
            dx = np.zeros(n)
            dx[k] = eps[k]
            J[:, k] = (residual(x + dx) - r) / eps[k]
        step = np.linalg.lstsq(J, -r, rcond=None)[0]
        x_new = x + step
        r_new = residual(x_new)
        cost_new = float(r_new @ r_new)
        if cost_new >= cost:
            break
        x, r, cost = x_new, r_new, cost_new
        if float(np.abs(step).max()) < 1e-9:
            break
    T_out, still_out, k_out = unpack(x)
    return T_out, still_out, k_out, float(np.sqrt(cost / (r.size / 2)))


def solve_hand_eye(
    views: list[BoardView],
    T_optical_board: dict[int, FloatArray],
    intrinsics: CameraIntrinsics,
    *,
    eye_in_hand: bool,
    refine: bool = True,
    refine_intrinsics: bool = True,
) -> HandEyeResult:
    """Solve the eye-in-hand (``eye_in_hand=True``: T_flange_optical) or eye-to-hand
    (T_base_optical) problem from ``views`` and their board poses (by view index).

    With ``refine``, the chosen method's solution is bundle-adjusted on the corners'
    reprojection error, with ``refine_intrinsics`` jointly with the focal lengths, principal
    point and radial distortion (:attr:`HandEyeResult.intrinsics`)."""
    what = "hand-eye" if eye_in_hand else "fixed camera extrinsics (eye-to-hand)"
    used = [v for v in views if v.index in T_optical_board]
    if len(used) < MIN_VIEWS:
        raise CalibrationError(f"{what}: {len(used)} views with a board pose, need at least {MIN_VIEWS}")
    T_bf = [v.T_base_flange for v in used]
    T_ob = [T_optical_board[v.index] for v in used]
    axis_spread = require_rotation_diversity([T[:3, :3] for T in T_bf], what)
    scores: dict[str, MethodScore] = {}
    for name, T in _candidates(T_bf, T_ob, eye_in_hand).items():
        _, mm, deg = pose_spread(_still_transforms(T, T_bf, T_ob, eye_in_hand))
        scores[name] = MethodScore(T, mm, deg)
    if not scores:
        raise CalibrationError(f"{what}: every OpenCV method failed; collect views with larger rotations")
    best = min(scores, key=lambda n: scores[n].score)
    T = scores[best].T
    T_still, mm, deg = pose_spread(_still_transforms(T, T_bf, T_ob, eye_in_hand))
    method = best
    if refine:
        T, T_still, intrinsics, rms = _refine(T, T_still, used, T_bf, intrinsics, eye_in_hand, refine_intrinsics)
        method = f"{best}+bundle_adjusted" + ("_with_intrinsics" if refine_intrinsics else "")
        # The still transform's spread with the views' own solvePnP poses at the refined intrinsics.
        T_ob = [T_optical_board_at(v, intrinsics) for v in used]
        _, mm, deg = pose_spread(_still_transforms(T, T_bf, T_ob, eye_in_hand))
    else:
        r = _reprojection_residuals(T, T_still, used, T_bf, intrinsics, eye_in_hand)
        rms = float(np.sqrt(np.mean(r.reshape(-1, 2) ** 2) * 2))
    return HandEyeResult(T, T_still, method, scores, mm, deg, rms, axis_spread, len(used), intrinsics)


def T_optical_board_at(view: BoardView, intrinsics: CameraIntrinsics) -> FloatArray:
    """The board's pose (4, 4) in the camera for one view (``cv2.solvePnP``), [m]."""
    ok, rvec, tvec = cv2.solvePnP(
        view.detection.board_m, view.detection.image_px, np.asarray(intrinsics.K), np.asarray(intrinsics.dist)
    )
    if not ok:
        raise CalibrationError(f"view {view.index}: no board pose (solvePnP failed)")
    return _T(np.asarray(cv2.Rodrigues(rvec)[0], dtype=float), np.asarray(tvec, dtype=float))
