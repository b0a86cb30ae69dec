"""The camera calibration runs the calibration tests share (each run once per test session).

Both cameras are calibrated by the real procedures on the sim rig (the same code as ``pbhw
calibrate handeye`` / ``fixed``, default options, seed 0) into one folder; the tests compare
what they wrote with the simulator's ground truth (the MJCF's camera placements and fovy).
"""

from __future__ import annotations

import atexit
import functools
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pinocchio as pin
from rich.console import Console

import pbhw.sim  # noqa: F401  (MUJOCO_GL=egl before mujoco is used)
from pbhw.calibration.calibration_file import CameraCalibration, camera_from_file
from pbhw.calibration.camera_procedures import ProcedureOptions, ProcedureRun, run_camera_procedure
from pbhw.rig import resolve_config
from pbhw.samples import FloatArray
from pbhw.sim.ground_truth_calibration import ground_truth_calibration_files
from pbhw.sim.scene import build_scene

SEED = 0


@functools.cache
def calibration_dir() -> Path:
    """The session's calibration output folder (removed when the test session's interpreter exits)."""
    path = Path(tempfile.mkdtemp(prefix="pbhw_camera_calibration_"))
    atexit.register(shutil.rmtree, path, ignore_errors=True)
    return path


@functools.cache
def camera_run(camera: str) -> ProcedureRun:
    """``pbhw calibrate handeye`` (camera ``finger``) or ``fixed`` on the sim rig, seed 0."""
    options = ProcedureOptions(out=calibration_dir(), rig="sim", seed=SEED)
    return run_camera_procedure(camera, options, intrinsics_only=False, console=Console(quiet=True))


@functools.cache
def ground_truth(device: str) -> CameraCalibration:
    """The simulator's true calibration of ``device`` at the sim rig's image size."""
    config = resolve_config("sim", seed=SEED)
    return camera_from_file(ground_truth_calibration_files(build_scene(config.task), config)[device])


def pose_error(T: FloatArray, T_true: FloatArray) -> tuple[float, float]:
    """(translation error [mm], rotation error [deg]) between two poses."""
    d_mm = 1e3 * float(np.linalg.norm(T[:3, 3] - T_true[:3, 3]))
    d_deg = float(np.degrees(np.linalg.norm(pin.log3(T[:3, :3].T @ T_true[:3, :3]))))
    return d_mm, d_deg
