"""Finger-camera hand-eye (T_flange_optical) against the simulator's true mount."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pinocchio as pin
import pytest
from camera_calibration_runs import camera_run, ground_truth, pose_error

from pbhw.calibration.calibration_poses import OverBoardPlan, require_rotation_diversity
from pbhw.calibration.camera_procedures import CAMERAS, ProcedureOptions, generate_poses
from pbhw.calibration.hand_eye import HAND_EYE_METHODS, solve_hand_eye
from pbhw.calibration.intrinsics import board_poses
from pbhw.errors import CalibrationError
from pbhw.sensing.camera_view import load_camera_calibration


def test_hand_eye_matches_ground_truth() -> None:
    run = camera_run("finger")
    calib = load_camera_calibration(run.calibration_path, "finger_camera", rig="sim", mount="flange")
    d_mm, d_deg = pose_error(calib.T_mount_optical, ground_truth("finger_camera").T_mount_optical)
    assert d_mm < 2.0, f"hand-eye translation off by {d_mm:.2f} mm"
    assert d_deg < 0.5, f"hand-eye rotation off by {d_deg:.3f} deg"
    # The run's own report of its errors against the truth says the same.
    assert run.sim_truth_errors["mount_err_mm"] == pytest.approx(d_mm, abs=1e-6)
    assert "sim_truth_mount_err_mm" in run.report_path.read_text()


def test_every_method_is_compared_and_the_choice_recorded() -> None:
    run = camera_run("finger")
    he = run.result.hand_eye
    assert set(he.methods) == set(HAND_EYE_METHODS)
    best = min(he.methods.values(), key=lambda m: m.score)
    assert he.method.startswith(next(n for n, m in he.methods.items() if m is best))
    text = run.calibration_path.read_text()
    assert he.method in text and "consistency_mm" in text
    assert "Hand-eye methods" in run.report_path.read_text()


def _about_z(angle_rad: float) -> np.ndarray:
    return np.asarray(pin.exp3(np.array([0.0, 0.0, angle_rad])))


def test_degenerate_motion_is_refused() -> None:
    """Rotations all about one axis: refused when solving and when generating the poses."""
    run = camera_run("finger")
    views = run.result.views
    degenerate = []
    for i, v in enumerate(views):
        T = v.T_base_flange.copy()
        T[:3, :3] = _about_z(0.2 * i) @ views[0].T_base_flange[:3, :3]
        degenerate.append(dataclasses.replace(v, T_base_flange=T))
    k = run.result.intrinsics
    with pytest.raises(CalibrationError, match=r"degenerate motion: all rotations are about one axis.*tilt the camera"):
        solve_hand_eye(degenerate, board_poses(degenerate, k), k, eye_in_hand=True)
    with pytest.raises(CalibrationError, match="degenerate motion"):
        require_rotation_diversity([np.eye(3), np.eye(3)], "test")
    flat = ProcedureOptions(out=run.calibration_path.parent, over_board=OverBoardPlan(max_tilt_deg=0.0))
    with pytest.raises(CalibrationError, match=r"finger_camera pose generation: degenerate motion"):
        generate_poses(CAMERAS["finger"], flat)


def test_generated_poses_rotate_about_non_parallel_axes() -> None:
    poses = generate_poses(CAMERAS["finger"], ProcedureOptions(out=camera_run("finger").calibration_path.parent))
    spread = require_rotation_diversity([T[:3, :3] for T in poses], "test")
    assert spread > 45.0
    assert not math.isnan(spread)


def test_camera_file_for_another_camera_or_size_is_a_clear_error() -> None:
    path = camera_run("finger").calibration_path
    with pytest.raises(CalibrationError, match=r"calibration of device 'finger_camera', not 'fixed_camera'"):
        load_camera_calibration(path, "fixed_camera", rig="sim")
    with pytest.raises(CalibrationError, match=r"calibrated at 320x240 px but the camera is configured for 640x480"):
        load_camera_calibration(path, "finger_camera", rig="sim", width_px=640, height_px=480)
    with pytest.raises(CalibrationError, match=r"calibrated on rig 'sim', this is rig 'bench'"):
        load_camera_calibration(path, "finger_camera", rig="bench")
