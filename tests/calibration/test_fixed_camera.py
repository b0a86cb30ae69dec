"""Fixed-camera extrinsics (eye-to-hand, T_base_optical) against the simulator's true pose."""

from __future__ import annotations

import json

import mujoco
from camera_calibration_runs import camera_run, ground_truth, pose_error

from pbhw.calibration.hand_eye import HAND_EYE_METHODS, ROBOT_WORLD_METHODS
from pbhw.sensing.camera_view import load_camera_calibration
from pbhw.sim.charuco_target import T_flange_board, board_scene_extra
from pbhw.sim.scene import build_scene, scene_extras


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


def test_carried_board_mount_matches_ground_truth() -> None:
    """Eye-to-hand also measures where the board sits on the flange (never told to it)."""
    with scene_extras(board_scene_extra("finger")):
        model = build_scene("open_cap")
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    d_mm, d_deg = pose_error(camera_run("fixed").result.hand_eye.T_still, T_flange_board(model, data))
    assert d_mm < 3.0 and d_deg < 0.5, (d_mm, d_deg)
