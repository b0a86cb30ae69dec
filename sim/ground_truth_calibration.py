"""The sim rig's ground-truth camera calibrations, written in the calibration file format.

Until the calibration procedures measure them, the simulated rig's camera parameters come
straight from the MJCF, so that the perception code reads them through the same loader
(:func:`pbhw.calibration.calibration_file.load_calibration` + ``camera_from_file``) as on the
bench:

* the finger camera (``finger_camera``, MJCF camera ``finger_cam``) moves with the arm: mount
  ``"flange"``, ``T_mount_optical`` = T_flange_optical, the pose of its OpenCV optical frame in
  the ``flange`` site frame (what hand-eye calibration measures);
* the fixed camera (``fixed_camera``, MJCF camera ``fixed_cam``): mount ``"base"``,
  ``T_mount_optical`` = T_base_optical (the world frame of the sim is the robot base frame);
* intrinsics: :func:`pbhw.sim.camera_geometry.camera_intrinsics` at the rig's configured image size
  (no distortion);
* ``method`` ``"sim_ground_truth"``.

The transforms are composed from the model's static placements (camera in its body, body in
its parent, site in its body), never from a simulated state, so they hold for every arm pose.
A camera and its mount must be connected by rigid (jointless) bodies only; otherwise this is a
:class:`~pbhw.errors.ConfigError`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from pbhw.calibration.calibration_file import CalibrationFile, CameraCalibration, calibration_path, create_calibration
from pbhw.errors import CalibrationError, ConfigError
from pbhw.franka_constants import FINGER_CAMERA, FIXED_CAMERA, FLANGE_SITE
from pbhw.rig_config import RigConfig
from pbhw.samples import FloatArray
from pbhw.sim.camera_geometry import T_CAM_OPTICAL, camera_id, camera_intrinsics

METHOD = "sim_ground_truth"
"""The ``method`` stamped on every file this module writes."""

WORLD_BODY_ID = 0


@dataclass(frozen=True)
class SimCameraSpec:
    """Which MJCF camera a rig device is and what it is mounted on.

    Attributes:
        device: The rig's device name (the calibration file's ``device``).
        mjcf_camera: The MJCF camera name.
        mount: ``"flange"`` (relative to the ``flange`` site) or ``"base"`` (world = base).
    """

    device: str
    mjcf_camera: str
    mount: str


SIM_CAMERAS: tuple[SimCameraSpec, ...] = (
    SimCameraSpec("finger_camera", FINGER_CAMERA, "flange"),
    SimCameraSpec("fixed_camera", FIXED_CAMERA, "base"),
)
"""The two cameras of the sim rig."""


def _pose(pos: FloatArray, quat_wxyz: FloatArray) -> FloatArray:
    T = np.eye(4)
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(quat_wxyz, dtype=float))
    T[:3, :3] = R.reshape(3, 3)
    T[:3, 3] = pos
    return T


def _T_ancestor_body(model: mujoco.MjModel, body: int, ancestor: int, what: str) -> FloatArray:
    """Pose of ``body`` in ``ancestor`` from the static body placements; ConfigError if a
    joint lies between them or ``ancestor`` is not an ancestor of ``body``."""
    T = np.eye(4)
    b = body
    while b != ancestor:
        if b == WORLD_BODY_ID:
            raise ConfigError("camera", f"{what}: body {model.body(ancestor).name!r} is not an ancestor of the camera")
        if int(model.body_jntnum[b]) != 0:
            raise ConfigError(
                "camera", f"{what}: body {model.body(b).name!r} between the camera and its mount has a joint"
            )
        T = _pose(model.body_pos[b], model.body_quat[b]) @ T
        b = int(model.body_parentid[b])
    return T


def _T_body_optical(model: mujoco.MjModel, cid: int) -> FloatArray:
    if int(model.cam_mode[cid]) != int(mujoco.mjtCamLight.mjCAMLIGHT_FIXED):
        raise ConfigError("camera", f"camera {model.camera(cid).name!r} is not rigidly mounted (mode fixed)")
    return _pose(model.cam_pos[cid], model.cam_quat[cid]) @ T_CAM_OPTICAL


def T_flange_optical(model: mujoco.MjModel, camera: str = FINGER_CAMERA, flange_site: str = FLANGE_SITE) -> FloatArray:
    """Pose (4, 4) of ``camera``'s OpenCV optical frame in the ``flange_site`` frame, [m]."""
    cid = camera_id(model, camera)
    sid = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, flange_site))
    if sid < 0:
        raise ConfigError("camera", f"no site {flange_site!r} in the scene")
    site_body = int(model.site_bodyid[sid])
    T_body_site = _pose(model.site_pos[sid], model.site_quat[sid])
    T_body_cambody = _T_ancestor_body(model, int(model.cam_bodyid[cid]), site_body, camera)
    return np.linalg.inv(T_body_site) @ T_body_cambody @ _T_body_optical(model, cid)


def T_base_optical(model: mujoco.MjModel, camera: str = FIXED_CAMERA) -> FloatArray:
    """Pose (4, 4) of a fixed ``camera``'s OpenCV optical frame in the base (= world) frame, [m]."""
    cid = camera_id(model, camera)
    T_world_cambody = _T_ancestor_body(model, int(model.cam_bodyid[cid]), WORLD_BODY_ID, camera)
    return T_world_cambody @ _T_body_optical(model, cid)


def ground_truth_camera(model: mujoco.MjModel, spec: SimCameraSpec, width_px: int, height_px: int) -> CameraCalibration:
    """The true calibration of one sim camera at ``width_px`` x ``height_px``."""
    if spec.mount == "flange":
        T = T_flange_optical(model, spec.mjcf_camera)
    elif spec.mount == "base":
        T = T_base_optical(model, spec.mjcf_camera)
    else:
        raise ConfigError("camera", f"{spec.device}: mount {spec.mount!r} must be 'flange' or 'base'")
    return CameraCalibration(camera_intrinsics(model, spec.mjcf_camera, width_px, height_px), spec.mount, T)


def ground_truth_calibration_files(model: mujoco.MjModel, config: RigConfig) -> dict[str, CalibrationFile]:
    """The sim rig's camera calibration files by device name (not yet written)."""
    sizes = {
        "finger_camera": (config.finger_camera.width_px, config.finger_camera.height_px),
        "fixed_camera": (config.fixed_camera.width_px, config.fixed_camera.height_px),
    }
    files: dict[str, CalibrationFile] = {}
    for spec in SIM_CAMERAS:
        width_px, height_px = sizes[spec.device]
        camera = ground_truth_camera(model, spec, width_px, height_px)
        files[spec.device] = CalibrationFile(
            kind="camera",
            device=spec.device,
            rig=config.kind,
            values=camera.to_values(),
            method=METHOD,
            source={"mjcf_camera": spec.mjcf_camera, "mount_frame": FLANGE_SITE if spec.mount == "flange" else "world"},
            quality={"rms_reprojection_px": 0.0},
        )
    return files


def write_ground_truth_calibrations(directory: str | Path, model: mujoco.MjModel, config: RigConfig) -> dict[str, Path]:
    """Write the sim rig's ground-truth camera calibrations into ``directory`` (one file per
    camera, :func:`calibration_path`), atomically; returns the paths by device name. A file
    already there is never replaced: CalibrationError naming it, before anything is written."""
    there = [p for p in (calibration_path(directory, s.device) for s in SIM_CAMERAS) if p.exists()]
    if there:
        raise CalibrationError(
            f"{', '.join(map(str, there))}: a calibration file is already there; ground truth is written only "
            "into a folder without one (fill_missing_ground_truth_calibrations fills in the missing ones)"
        )
    written = fill_missing_ground_truth_calibrations(directory, model, config)
    missing = [s.device for s in SIM_CAMERAS if s.device not in written]
    if missing:
        raise CalibrationError(f"{directory}: {missing} written by another process meanwhile; not replaced")
    return written


def fill_missing_ground_truth_calibrations(
    directory: str | Path, model: mujoco.MjModel, config: RigConfig
) -> dict[str, Path]:
    """Write the ground-truth calibration of each sim camera whose file is missing from
    ``directory``; a file that is there (calibrated, or filled in earlier) is never replaced.
    Returns the paths written, by device name, in :data:`SIM_CAMERAS` order (empty if none)."""
    written: dict[str, Path] = {}
    for device, calib in ground_truth_calibration_files(model, config).items():
        path = calibration_path(directory, device)
        if create_calibration(path, calib):
            written[device] = path
    return written
