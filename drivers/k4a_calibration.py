"""The Azure Kinect's factory calibration and the depth registration to the colour image.

:class:`K4aCalibration` parses the ``calibration.json`` a device or a recording carries into one
:class:`K4aCameraModel` per camera at the configured modes: pinhole ``K`` [px] and the K4A
rational distortion, fitted by the 5-coefficient model (:func:`fit_dist5`, ``fit_error_px``).
:class:`DepthRegistration` maps a depth image (depth camera, [mm]) into the colour camera's
geometry: each valid pixel lifted to 3-D, moved into the colour camera and projected, the nearest
surface winning; along the colour camera's axis [m], 0 where unknown. In full: docs/drivers.md.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from pbhw.errors import CalibrationError, DeviceError
from pbhw.samples import CameraIntrinsics, FloatArray

# (calibration image size [px], crop offset [px], output size [px]) of each K4A mode: the
# colour sensor is 4096x3072 (16:9 modes crop 384 rows top and bottom), the depth sensor
# 1024x1024 (2x2-binned modes are 512x512).
COLOR_MODES: dict[str, tuple[tuple[int, int], tuple[int, int], tuple[int, int]]] = {
    "720p": ((4096, 3072), (0, 384), (1280, 720)),
    "1080p": ((4096, 3072), (0, 384), (1920, 1080)),
    "1440p": ((4096, 3072), (0, 384), (2560, 1440)),
    "2160p": ((4096, 3072), (0, 384), (3840, 2160)),
    "1536p": ((4096, 3072), (0, 0), (2048, 1536)),
    "3072p": ((4096, 3072), (0, 0), (4096, 3072)),
}
DEPTH_MODES: dict[str, tuple[tuple[int, int], tuple[int, int], tuple[int, int]]] = {
    "NFOV_UNBINNED": ((1024, 1024), (192, 180), (640, 576)),
    "NFOV_2X2BINNED": ((512, 512), (96, 90), (320, 288)),
    "WFOV_UNBINNED": ((1024, 1024), (0, 0), (1024, 1024)),
    "WFOV_2X2BINNED": ((512, 512), (0, 0), (512, 512)),
}
DEPTH_UNIT_M = 1e-3  # K4A depth is in millimetres


@dataclass(frozen=True)
class K4aCameraModel:
    """One K4A camera at one mode: pinhole ``K`` [px], the 8 rational distortion coefficients
    (OpenCV order), the 5-coefficient fit to them and its worst error over the image [px]."""

    width_px: int
    height_px: int
    K: FloatArray
    dist_rational: FloatArray
    dist5: FloatArray
    fit_error_px: float

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return CameraIntrinsics(self.width_px, self.height_px, self.K.copy(), self.dist5.copy())


def fit_dist5(K: FloatArray, dist8: FloatArray, width_px: int, height_px: int) -> tuple[FloatArray, float]:
    """Least-squares (k1, k2, p1, p2, k3) reproducing the rational model ``dist8`` on a grid of
    the image, and the worst pixel error of the fit there. The model is linear in the
    coefficients once the undistorted normalised points are known."""
    us, vs = np.meshgrid(np.linspace(0, width_px - 1, 48), np.linspace(0, height_px - 1, 36))
    px = np.column_stack((us.ravel(), vs.ravel())).astype(np.float64)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    xy = cv2.undistortPoints(px.reshape(-1, 1, 2), K, dist8, None, None, None, crit).reshape(-1, 2)
    x, y = xy[:, 0], xy[:, 1]
    xd = (px[:, 0] - K[0, 2]) / K[0, 0]
    yd = (px[:, 1] - K[1, 2]) / K[1, 1]
    r2 = x * x + y * y
    # xd - x = x (k1 r2 + k2 r4 + k3 r6) + 2 p1 x y + p2 (r2 + 2 x^2), yd - y likewise.
    ax = np.column_stack((x * r2, x * r2**2, 2 * x * y, r2 + 2 * x * x, x * r2**3))
    ay = np.column_stack((y * r2, y * r2**2, r2 + 2 * y * y, 2 * x * y, y * r2**3))
    coef, *_ = np.linalg.lstsq(np.vstack((ax, ay)), np.concatenate((xd - x, yd - y)), rcond=None)
    proj, _ = cv2.projectPoints(np.column_stack((x, y, np.ones_like(x))), np.zeros(3), np.zeros(3), K, coef)
    err = float(np.max(np.linalg.norm(proj.reshape(-1, 2) - px, axis=1)))
    return coef, err


def _camera_model(
    cam: dict[str, Any], mode: tuple[tuple[int, int], tuple[int, int], tuple[int, int]]
) -> K4aCameraModel:
    (cw, ch), (ox, oy), (w, h) = mode
    intr = cam["Intrinsics"]
    p = [float(v) for v in intr["ModelParameters"]]
    model = intr["ModelType"]
    if model not in ("CALIBRATION_LensDistortionModelBrownConrady", "CALIBRATION_LensDistortionModelRational6KT"):
        raise CalibrationError(f"K4A calibration: lens model {model!r} is not supported")
    if len(p) < 14:
        raise CalibrationError(f"K4A calibration: {len(p)} model parameters, expected 14")
    cx, cy, fx, fy, k1, k2, k3, k4, k5, k6, codx, cody, p2, p1 = p[:14]
    if codx or cody:
        raise CalibrationError(f"K4A calibration: a centre of distortion ({codx}, {cody}) is not representable")
    scale = w / (cw - 2 * ox)
    K = np.array(
        [[fx * cw * scale, 0.0, (cx * cw - ox) * scale - 0.5], [0.0, fy * ch * scale, (cy * ch - oy) * scale - 0.5],
         [0.0, 0.0, 1.0]]
    )  # fmt: skip
    dist8 = np.array([k1, k2, p1, p2, k3, k4, k5, k6])
    dist5, err = fit_dist5(K, dist8, w, h)
    return K4aCameraModel(w, h, K, dist8, dist5, err)


@dataclass(frozen=True)
class K4aCalibration:
    """The factory calibration of one device at one colour and depth mode.

    Attributes:
        color, depth: The two cameras' models.
        T_color_depth: Pose (4, 4) of the depth camera in the colour camera: ``p_color =
            T_color_depth @ p_depth`` [m] (K4A's depth-to-colour extrinsics).
        raw_json: The calibration as the device gave it.
    """

    color: K4aCameraModel
    depth: K4aCameraModel
    T_color_depth: FloatArray
    raw_json: str = field(repr=False)

    @classmethod
    def from_json(cls, text: str, color_resolution: str = "720p", depth_mode: str = "NFOV_UNBINNED") -> K4aCalibration:
        """Parse a K4A ``calibration.json`` (CalibrationError for anything unexpected)."""
        if color_resolution not in COLOR_MODES:
            raise CalibrationError(f"colour resolution {color_resolution!r} is not one of {list(COLOR_MODES)}")
        if depth_mode not in DEPTH_MODES:
            raise CalibrationError(f"depth mode {depth_mode!r} is not one of {list(DEPTH_MODES)}")
        try:
            cams = {c["Purpose"]: c for c in json.loads(text)["CalibrationInformation"]["Cameras"]}
            depth_cam, color_cam = cams["CALIBRATION_CameraPurposeDepth"], cams["CALIBRATION_CameraPurposePhotoVideo"]
            R = np.array(color_cam["Rt"]["Rotation"], dtype=float).reshape(3, 3)
            t = np.array(color_cam["Rt"]["Translation"], dtype=float)
            if np.abs(np.array(depth_cam["Rt"]["Rotation"], dtype=float) - np.eye(3).ravel()).max() > 1e-9:
                raise CalibrationError("K4A calibration: the depth camera is not the reference frame")
            color = _camera_model(color_cam, COLOR_MODES[color_resolution])
            depth = _camera_model(depth_cam, DEPTH_MODES[depth_mode])
        except (KeyError, TypeError, ValueError, json.JSONDecodeError) as exc:
            raise CalibrationError(f"K4A calibration: not a valid calibration.json ({exc!r})") from exc
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        return cls(color, depth, T, text)


class DepthRegistration:
    """Depth (depth camera, [mm] uint16) to depth in the colour camera's geometry ([m] float32);
    see the module docstring. The depth pixels' rays are computed once; per frame the work is
    elementwise float32 arithmetic (no BLAS: a threaded matmul stalls on a loaded machine)."""

    def __init__(self, calib: K4aCalibration) -> None:
        d, c = calib.depth, calib.color
        us, vs = np.meshgrid(np.arange(d.width_px, dtype=np.float64), np.arange(d.height_px, dtype=np.float64))
        px = np.column_stack((us.ravel(), vs.ravel())).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
        rays = cv2.undistortPoints(px, d.K, d.dist_rational, None, None, None, crit).reshape(-1, 2)
        self._ray_x = np.ascontiguousarray(rays[:, 0], dtype=np.float32)
        self._ray_y = np.ascontiguousarray(rays[:, 1], dtype=np.float32)
        self._T = calib.T_color_depth
        self._color = c
        self.shape = (d.height_px, d.width_px)

    def points_color_m(self, depth_mm: NDArray[np.uint16]) -> tuple[NDArray[np.float32], NDArray[np.intp]]:
        """3-D points [m] (N, 3) in the colour camera of the valid depth pixels, and their flat
        indices in the depth image."""
        if depth_mm.shape != self.shape:
            raise DeviceError(f"depth image is {depth_mm.shape}, the calibration's depth mode is {self.shape}")
        flat = depth_mm.ravel()
        idx = np.flatnonzero(flat)
        z = flat[idx].astype(np.float32) * np.float32(DEPTH_UNIT_M)
        x, y = self._ray_x[idx] * z, self._ray_y[idx] * z
        R, t = self._T[:3, :3].astype(np.float32), self._T[:3, 3].astype(np.float32)
        out = np.empty((idx.size, 3), np.float32)
        for i in range(3):
            out[:, i] = R[i, 0] * x + R[i, 1] * y + R[i, 2] * z + t[i]
        return out, idx

    def project_px(self, p_color_m: NDArray[np.floating]) -> NDArray[np.float32]:
        """Colour pixels (N, 2) of colour-camera points (N, 3) [m] with z > 0, with the rational
        model (the formula of ``cv2.projectPoints`` with 8 coefficients)."""
        K, (k1, k2, p1, p2, k3, k4, k5, k6) = self._color.K, (np.float32(v) for v in self._color.dist_rational)
        inv_z = np.float32(1.0) / p_color_m[:, 2]
        x, y = p_color_m[:, 0] * inv_z, p_color_m[:, 1] * inv_z
        xx, yy, xy = x * x, y * y, x * y
        r2 = xx + yy
        radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        xd = x * radial + 2 * p1 * xy + p2 * (r2 + 2 * xx)
        yd = y * radial + p1 * (r2 + 2 * yy) + 2 * p2 * xy
        return np.column_stack(
            (np.float32(K[0, 0]) * xd + np.float32(K[0, 2]), np.float32(K[1, 1]) * yd + np.float32(K[1, 2]))
        )

    def __call__(self, depth_mm: NDArray[np.uint16]) -> NDArray[np.float32]:
        p, _ = self.points_color_m(depth_mm)
        p = p[p[:, 2] > 0]
        uv = self.project_px(p)
        w, h = self._color.width_px, self._color.height_px
        # Nearest point per pixel whose centre is the top-left of its 2x2 footprint, in a buffer
        # padded by one pixel up and left; then the footprint as a 2x2 minimum of that buffer.
        u0 = np.floor(uv[:, 0]).astype(np.intp) + 1
        v0 = np.floor(uv[:, 1]).astype(np.intp) + 1
        ok = (u0 >= 0) & (u0 <= w) & (v0 >= 0) & (v0 <= h)
        flat = np.full((h + 1) * (w + 1), np.inf, dtype=np.float32)
        np.minimum.at(flat, v0[ok] * (w + 1) + u0[ok], p[ok, 2])
        nearest = flat.reshape(h + 1, w + 1)
        out = np.minimum(np.minimum(nearest[1:, 1:], nearest[1:, :-1]), np.minimum(nearest[:-1, 1:], nearest[:-1, :-1]))
        out[np.isinf(out)] = 0.0
        return out
