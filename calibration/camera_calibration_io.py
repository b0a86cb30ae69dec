"""Writing and reading what the camera calibration procedures produce.

In an output folder ``DIR`` (the one ``SensingPipeline`` and ``pbhw eval --calibration`` read):

* ``<device>.json``: the full camera calibration (intrinsics and mount pose) in the
  calibration file format (:mod:`pbhw.calibration.calibration_file`), written by ``pbhw
  calibrate handeye`` (finger camera) and ``pbhw calibrate fixed`` (fixed camera);
* ``<device>_intrinsics.json``: intrinsics alone, same format and checks (kind ``camera``,
  ``values`` without a mount), written by ``pbhw calibrate intrinsics`` and read by the two
  commands above as their starting model;
* ``<device>_<procedure>_views.npz``: the data a calibration was computed from (detected corner
  ids and pixels, board-frame corners, flange poses, joint positions, times), pointed to by the
  file's ``source``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pbhw.calibration.calibration_file import (
    CalibrationFile,
    CameraCalibration,
    camera_intrinsics_from_values,
    load_calibration,
    write_calibration,
)
from pbhw.calibration.view_collection import BoardView
from pbhw.errors import CalibrationError
from pbhw.samples import CameraIntrinsics


def camera_file_path(directory: str | Path, device: str) -> Path:
    """``DIR/<device>.json`` (the file the sensing pipeline loads)."""
    return Path(directory) / f"{device}.json"


def intrinsics_file_path(directory: str | Path, device: str) -> Path:
    """``DIR/<device>_intrinsics.json``."""
    return Path(directory) / f"{device}_intrinsics.json"


def save_views(path: str | Path, views: list[BoardView]) -> Path:
    """Write the views' data to an ``.npz`` (corners concatenated, ``view_of_corner`` says
    which view each belongs to)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        path,
        view_index=np.array([v.index for v in views]),
        time_s=np.array([v.time_s for v in views]),
        T_base_flange=np.array([v.T_base_flange for v in views]).reshape(-1, 4, 4),
        q_rad=np.array([v.q_rad for v in views]).reshape(-1, 7),
        view_of_corner=np.concatenate([np.full(v.detection.n_corners, v.index) for v in views]),
        corner_id=np.concatenate([v.detection.ids for v in views]),
        image_px=np.concatenate([v.detection.image_px for v in views]),
        board_m=np.concatenate([v.detection.board_m for v in views]),
    )
    return path


def write_intrinsics_file(
    path: str | Path,
    device: str,
    rig: str,
    intrinsics: CameraIntrinsics,
    source: dict[str, Any],
    quality: dict[str, Any],
) -> Path:
    """Write an intrinsics-only calibration of ``device``."""
    values = {
        "width_px": intrinsics.width_px,
        "height_px": intrinsics.height_px,
        "K_px": np.asarray(intrinsics.K).tolist(),
        "dist": np.asarray(intrinsics.dist).tolist(),
    }
    calib = CalibrationFile(
        kind="camera",
        device=device,
        rig=rig,
        values=values,
        method="charuco_intrinsics",
        source=source,
        quality=quality,
    )
    return write_calibration(path, calib)


def load_intrinsics_file(
    path: str | Path, device: str, *, rig: str | None, width_px: int, height_px: int
) -> CameraIntrinsics:
    """Read an intrinsics-only (or a full) camera calibration of ``device``, checked: schema,
    device, rig, finiteness, and the image size the camera is configured for."""
    calib = load_calibration(path, kind="camera", device=device, rig=rig)
    v, where = calib.values, f"{path}"
    w, h = v.get("width_px"), v.get("height_px")
    if (w, h) != (width_px, height_px) and isinstance(w, int) and isinstance(h, int):
        raise CalibrationError(
            f"{where}: intrinsics for {w}x{h} px but {device} is configured for {width_px}x{height_px} px; "
            "recalibrate at this size (pbhw calibrate intrinsics) or configure the camera to match"
        )
    return camera_intrinsics_from_values(v, where, width_px=width_px, height_px=height_px)


def write_camera_file(
    directory: str | Path,
    device: str,
    rig: str,
    camera: CameraCalibration,
    method: str,
    source: dict[str, Any],
    quality: dict[str, Any],
) -> Path:
    """Write ``DIR/<device>.json`` (the full calibration the sensing pipeline loads)."""
    calib = CalibrationFile(
        kind="camera", device=device, rig=rig, values=camera.to_values(), method=method, source=source, quality=quality
    )
    return write_calibration(camera_file_path(directory, device), calib)
