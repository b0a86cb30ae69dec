"""The sim's ChArUco boards: rendered and detected where the scene says they are."""

from __future__ import annotations

import cv2
import mujoco
import numpy as np
import pytest

import pbhw.sim  # noqa: F401  (MUJOCO_GL=egl before mujoco renders)
from pbhw.calibration.calibration_poses import BeforeCameraPlan, OverBoardPlan
from pbhw.calibration.charuco_board import FINGER_BOARD, TABLE_BOARD
from pbhw.control.kinematics import ArmKinematics
from pbhw.franka_constants import Q_READY_RAD
from pbhw.rig import resolve_config
from pbhw.sim.camera_geometry import T_world_optical, camera_intrinsics
from pbhw.sim.camera_renderer import CameraRenderer
from pbhw.sim.charuco_target import T_flange_board, T_world_board, board_scene_extra
from pbhw.sim.scene import arm_xml_path, scene_extras
from pbhw.sim.world import SimWorld


@pytest.mark.parametrize(
    ("placement", "camera", "board"), [("table", "finger_cam", TABLE_BOARD), ("finger", "fixed_cam", FINGER_BOARD)]
)
def test_rendered_board_is_where_the_scene_says(placement: str, camera: str, board) -> None:
    with scene_extras(board_scene_extra(placement)):
        world = SimWorld(resolve_config("sim", seed=0))
    kin = ArmKinematics(arm_xml_path())
    if placement == "table":
        plan = OverBoardPlan()
        T_ee = np.eye(4)
        T_ee[:3, :3] = np.diag([1.0, -1.0, -1.0])
        T_ee[:3, 3] = np.asarray(plan.board_centre_base_m) + np.array([0.0, 0.0, 0.13])
    else:
        plan_b = BeforeCameraPlan()
        T_board_centre = np.eye(4)
        f = np.asarray(plan_b.facing_base) / np.linalg.norm(plan_b.facing_base)
        x = np.cross([0.0, 0.0, -1.0], f)
        x /= np.linalg.norm(x)
        T_board_centre[:3, :3] = np.column_stack((x, np.cross(f, x), f))
        T_board_centre[:3, 3] = plan_b.region_centre_base_m
        T_ee = T_board_centre @ np.linalg.inv(np.array(plan_b.T_ee_board_centre))
    world.reset(kin.inverse_kinematics(T_ee[:3, 3], T_ee[:3, :3], Q_READY_RAD, q_posture=Q_READY_RAD))
    renderer = CameraRenderer(world, camera, 320, 240)
    try:
        renderer.update(world.data)
        rgb = renderer.render_rgb()
    finally:
        renderer.close()
    det = board.detect(rgb)
    assert det.n_corners >= 0.6 * board.n_corners
    # The board's true corners, projected through the true camera, land on the detected ones.
    K = camera_intrinsics(world.model, camera, 320, 240).K
    mujoco.mj_kinematics(world.model, world.data)
    T_optical_board = np.linalg.inv(T_world_optical(world, camera)) @ T_world_board(world.model, world.data, placement)
    rvec = cv2.Rodrigues(T_optical_board[:3, :3])[0]
    projected, _ = cv2.projectPoints(det.board_m, rvec, T_optical_board[:3, 3], K, np.zeros(5))
    rms_px = float(np.sqrt(np.mean(np.sum((projected.reshape(-1, 2) - det.image_px) ** 2, axis=1))))
    assert rms_px < 0.3, rms_px
    if placement == "finger":  # the carried board's pose in the flange is the same at any arm pose
        T_a = T_flange_board(world.model, world.data)
        world.reset(Q_READY_RAD)
        mujoco.mj_kinematics(world.model, world.data)
        assert np.allclose(T_flange_board(world.model, world.data), T_a, atol=1e-9)
