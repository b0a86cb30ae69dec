"""Camera intrinsics from ChArUco views: ``cv2.calibrateCameraExtended`` with per-view errors
and outlier-view rejection.

The model is OpenCV's pinhole with radial distortion k1, k2; k3 and the tangential terms p1,
p2 are held at 0 (``CALIBRATION_FLAGS``): with the board filling only part of the view, k3
trades off against the focal length and p1, p2 against the principal point, adding error, not
accuracy (in sim, with p1, p2 free the fixed camera's principal point came out 2.3 px off,
0.2 px with them held). After a fit, a view whose RMS reprojection error
exceeds ``outlier_factor`` times the median view's (and ``outlier_floor_px``) is rejected and
the fit repeated, the worst view first, until none is; the rejected views and their errors are
reported. Fewer than ``min_views`` views before or after rejection is a
:class:`~pbhw.errors.CalibrationError`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pbhw.calibration.view_collection import BoardView
from pbhw.errors import CalibrationError
from pbhw.samples import CameraIntrinsics, FloatArray

CALIBRATION_FLAGS = cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST
METHOD = "opencv_calibrateCamera_charuco"


@dataclass(frozen=True)
class IntrinsicsResult:
    """A calibrated camera model and how well it fits.

    Attributes:
        intrinsics: K [px] and distortion (k1, k2, p1, p2, k3) at the image size.
        rms_px: Overall RMS reprojection error of the kept views, [px].
        per_view_rms_px: RMS error of each kept view, by view index, [px].
        rejected_rms_px: RMS error of each rejected view at its rejection, by view index, [px].
        std_fx_fy_cx_cy_px: Standard deviations of fx, fy, cx, cy from the fit, [px].
        T_optical_board: Board pose (4, 4) in the camera of each kept view, by view index, [m].
    """

    intrinsics: CameraIntrinsics
    rms_px: float
    per_view_rms_px: dict[int, float]
    rejected_rms_px: dict[int, float]
    std_fx_fy_cx_cy_px: tuple[float, float, float, float]
    T_optical_board: dict[int, FloatArray]

    def quality(self) -> dict[str, object]:
        """The figures stored in a calibration file's ``quality``."""
        return {
            "rms_reprojection_px": self.rms_px,
            "views_used": len(self.per_view_rms_px),
            "views_rejected": len(self.rejected_rms_px),
            "rejected_rms_px": {str(k): v for k, v in self.rejected_rms_px.items()},
            "per_view_rms_px": {str(k): v for k, v in self.per_view_rms_px.items()},
            "std_fx_fy_cx_cy_px": list(self.std_fx_fy_cx_cy_px),
        }


def pose_matrix(rvec: FloatArray, tvec: FloatArray) -> FloatArray:
    """Homogeneous transform (4, 4) from an OpenCV rotation vector and translation."""
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=float).reshape(3))[0]
    T[:3, 3] = np.asarray(tvec, dtype=float).reshape(3)
    return T


def _fit(
    views: list[BoardView], size: tuple[int, int]
) -> tuple[float, FloatArray, FloatArray, list[FloatArray], list[FloatArray], FloatArray, FloatArray]:
    obj = [v.detection.board_m.astype(np.float32) for v in views]
    img = [v.detection.image_px.astype(np.float32) for v in views]
    rms, K, dist, rvecs, tvecs, std_int, _std_ext, per_view = cv2.calibrateCameraExtended(
        obj, img, size, np.eye(3), np.zeros(5), flags=CALIBRATION_FLAGS
    )
    return (
        float(rms),
        np.asarray(K, dtype=float),
        np.asarray(dist, dtype=float),
        [np.asarray(r, dtype=float) for r in rvecs],
        [np.asarray(t, dtype=float) for t in tvecs],
        np.asarray(std_int, dtype=float).ravel(),
        np.asarray(per_view, dtype=float).ravel(),
    )


def calibrate_intrinsics(
    views: list[BoardView],
    width_px: int,
    height_px: int,
    *,
    min_views: int = 8,
    outlier_factor: float = 3.0,
    outlier_floor_px: float = 0.5,
) -> IntrinsicsResult:
    """Fit the intrinsics to ``views`` (rejecting outlier views, see the module docstring)."""
    if len(views) < min_views:
        raise CalibrationError(
            f"intrinsics: {len(views)} views given, need at least {min_views}; collect more views of the board"
        )
    kept = list(views)
    rejected: dict[int, float] = {}
    size = (width_px, height_px)
    while True:
        rms, K, dist, rvecs, tvecs, std, per_view = _fit(kept, size)
        limit = max(outlier_factor * float(np.median(per_view)), outlier_floor_px)
        worst = int(np.argmax(per_view))
        if per_view[worst] <= limit:
            break
        rejected[kept[worst].index] = float(per_view[worst])
        del kept[worst]
        if len(kept) < min_views:
            raise CalibrationError(
                f"intrinsics: after rejecting {len(rejected)} outlier views only {len(kept)} remain "
                f"(need {min_views}); check the board image is sharp and flat, and collect more views"
            )
    dist5 = np.zeros(5)
    dist5[: min(5, dist.size)] = np.asarray(dist, dtype=float).ravel()[:5]
    return IntrinsicsResult(
        intrinsics=CameraIntrinsics(width_px, height_px, np.asarray(K, dtype=float), dist5),
        rms_px=rms,
        per_view_rms_px={v.index: float(e) for v, e in zip(kept, per_view, strict=True)},
        rejected_rms_px=rejected,
        std_fx_fy_cx_cy_px=(float(std[0]), float(std[1]), float(std[2]), float(std[3])),
        T_optical_board={v.index: pose_matrix(r, t) for v, r, t in zip(kept, rvecs, tvecs, strict=True)},
    )


def board_poses(views: list[BoardView], intrinsics: CameraIntrinsics) -> dict[int, FloatArray]:
    """Board pose (4, 4) in the camera of each view, by view index (``cv2.solvePnP``,
    iterative, with the given intrinsics), [m]."""
    poses = {}
    K, dist = np.asarray(intrinsics.K, dtype=float), np.asarray(intrinsics.dist, dtype=float)
    for v in views:
        ok, rvec, tvec = cv2.solvePnP(v.detection.board_m, v.detection.image_px, K, dist)
        if ok:
            poses[v.index] = pose_matrix(np.asarray(rvec, dtype=float), np.asarray(tvec, dtype=float))
    return poses
