"""Camera geometry for two-view triangulation: a :class:`CameraView` is one camera at one
instant, its intrinsics ``K`` / ``dist`` (OpenCV order) and ``T_base_optical`` (4, 4) of its
OpenCV optical frame [m, base frame "O"]. The finger camera's comes from the arm's forward
kinematics and the hand-eye calibration (:func:`finger_camera_view`), the fixed camera's from
its extrinsics (:func:`fixed_camera_view`); both calibrations are loaded and checked by
:func:`load_camera_calibration`. Pixels are OpenCV pixel-centre coordinates.

The conventions in full: docs/triangulation.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from pbhw.calibration.calibration_file import CameraCalibration, camera_from_file, load_calibration
from pbhw.control.kinematics import ArmKinematics
from pbhw.errors import CalibrationError
from pbhw.franka_constants import FLANGE_SITE
from pbhw.samples import CameraIntrinsics, FloatArray

# -- calibration ------------------------------------------------------------------------------


def load_camera_calibration(
    path: str | Path,
    device: str,
    *,
    rig: str | None = None,
    width_px: int | None = None,
    height_px: int | None = None,
    max_age_days: float | None = None,
    mount: str | None = None,
) -> CameraCalibration:
    """Load and check the camera calibration of ``device`` from ``path``.

    Raises :class:`~pbhw.errors.CalibrationError` (with what to do) for a missing, malformed,
    non-finite (NaN/Inf), stale or mismatched file (device, rig, image size, or ``mount`` when
    given).
    """
    calib = camera_from_file(
        load_calibration(path, kind="camera", device=device, rig=rig, max_age_days=max_age_days),
        width_px=width_px,
        height_px=height_px,
    )
    if mount is not None and calib.mount != mount:
        raise CalibrationError(f"{path}: {device} is mounted on {calib.mount!r}, expected {mount!r}")
    return calib


# -- camera geometry --------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class CameraView:
    """One camera at one instant.

    Attributes:
        intrinsics: Camera matrix ``K`` [px] and distortion at the image size used.
        T_base_optical: Pose (4, 4) of the OpenCV optical frame in the base frame, [m].
    """

    intrinsics: CameraIntrinsics
    T_base_optical: FloatArray
    _T_optical_base: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        # Computed once: triangulation reads it a dozen times per point.
        T = np.eye(4)
        R = self.T_base_optical[:3, :3]
        T[:3, :3] = R.T
        T[:3, 3] = -R.T @ self.T_base_optical[:3, 3]
        T.flags.writeable = False
        object.__setattr__(self, "_T_optical_base", T)

    @property
    def T_optical_base(self) -> FloatArray:
        """Inverse pose (4, 4): base-frame points into the optical frame (read-only)."""
        return self._T_optical_base

    @property
    def center_base_m(self) -> FloatArray:
        """The camera's centre of projection in the base frame (3,), [m]."""
        return np.array(self.T_base_optical[:3, 3])

    def projection_matrix_px(self) -> FloatArray:
        """``P = K [R_optical_base | t_optical_base]`` (3, 4): base-frame points to pixels
        (undistorted)."""
        return np.asarray(self.intrinsics.K, dtype=float) @ self.T_optical_base[:3]

    def project_px(self, p_base_m: FloatArray) -> FloatArray:
        """Pixels (N, 2) of base-frame points (N, 3) or (3,), with the distortion model (the
        formula of ``cv2.projectPoints``: k1, k2, p1, p2, k3); NaN/Inf for points at z = 0."""
        p = np.asarray(p_base_m, dtype=float).reshape(-1, 3)
        T = self.T_optical_base
        p_opt = p @ T[:3, :3].T + T[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = p_opt[:, 0] / p_opt[:, 2], p_opt[:, 1] / p_opt[:, 2]
        k1, k2, p1, p2, k3 = (float(c) for c in self.intrinsics.dist)
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        K = self.intrinsics.K
        return np.column_stack((K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]))

    def depth_m(self, p_base_m: FloatArray) -> float:
        """z of a base-frame point (3,) in the optical frame, [m] (> 0 in front)."""
        T = self.T_optical_base
        return float(T[2, :3] @ p_base_m + T[2, 3])


def finger_camera_view(
    kinematics: ArmKinematics, q_rad: FloatArray, camera: CameraCalibration, flange_frame: str = FLANGE_SITE
) -> CameraView:
    """The finger camera's view at joint positions ``q_rad`` (7,), [rad]:
    ``T_base_optical = FK(q, flange) @ T_flange_optical``."""
    if camera.mount != "flange":
        raise CalibrationError(
            f"the finger camera must be mounted on the flange, its calibration says {camera.mount!r}"
        )
    T_base_flange = kinematics.pose(np.asarray(q_rad, dtype=float), flange_frame)
    return CameraView(camera.intrinsics, T_base_flange @ camera.T_mount_optical)


def fixed_camera_view(camera: CameraCalibration) -> CameraView:
    """The fixed camera's view (its extrinsics, mount ``"base"``)."""
    if camera.mount != "base":
        raise CalibrationError(f"the fixed camera must be mounted on the base, its calibration says {camera.mount!r}")
    return CameraView(camera.intrinsics, np.array(camera.T_mount_optical))


def undistort_normalized(uv_px: FloatArray, intrinsics: CameraIntrinsics) -> FloatArray:
    """Normalized, undistorted image coordinates (N, 2) of pixels (N, 2) or (2,)
    (``cv2.undistortPoints`` without ``P``: ``(x, y)`` with ``p_optical ~ (x, y, 1)``)."""
    src = np.asarray(uv_px, dtype=np.float64).reshape(-1, 1, 2)
    dst = cv2.undistortPoints(src, np.asarray(intrinsics.K, dtype=np.float64), np.asarray(intrinsics.dist))
    return np.asarray(dst, dtype=float).reshape(-1, 2)
