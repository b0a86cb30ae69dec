"""Fixed-camera extrinsics (eye-to-hand, T_base_optical) against the simulator's true pose."""

from __future__ import annotations

import json

from camera_calibration_runs import camera_run, ground_truth, pose_error

from pbhw.calibration.hand_eye import HAND_EYE_METHODS, ROBOT_WORLD_METHODS
from pbhw.triangulation import load_camera_calibration


def test_fixed_camera_extrinsics_match_ground_truth() -> None:
    run = camera_run("fixed")
    calib = load_camera_calibration(run.calibration_path, "fixed_camera", rig="sim", mount="base")
    d_mm, d_deg = pose_error(calib.T_mount_optical, ground_truth("fixed_camera").T_mount_optical)
    assert d_mm < 3.0, f"extrinsics translation off by {d_mm:.2f} mm"
    assert d_deg < 0.5, f"extrinsics rotation off by {d_deg:.3f} deg"


def test_fixed_camera_compares_hand_eye_and_robot_world_methods() -> None:
    run = camera_run("fixed")
    assert set(run.result.hand_eye.methods) == set(HAND_EYE_METHODS) | set(ROBOT_WORLD_METHODS)
    data = json.loads(run.calibration_path.read_text())
    assert data["method"].startswith("charuco_hand_eye:")
    assert data["source"]["procedure"] == "eye_to_hand"
    assert (run.calibration_path.parent / data["source"]["views_data"]).exists()
    assert data["quality"]["hand_eye"]["views_used"] >= 12
