"""Camera intrinsics from ChArUco views against the simulator's true intrinsics (fovy)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from camera_calibration_runs import camera_run, ground_truth
from rich.console import Console

from pbhw.calibration.arm_poser import ArmPoser
from pbhw.calibration.calibration_poses import OverBoardPlan, camera_over_board_poses
from pbhw.calibration.camera_calibration_io import load_intrinsics_file, write_intrinsics_file
from pbhw.calibration.camera_procedures import CAMERAS, open_calibration_rig
from pbhw.calibration.charuco_board import FINGER_BOARD
from pbhw.calibration.intrinsics import calibrate_intrinsics
from pbhw.calibration.view_collection import CollectionCriteria, ConsoleFeedback, collect_views
from pbhw.errors import CalibrationError
from pbhw.sensing.camera_view import load_camera_calibration
from pbhw.sim.charuco_target import board_scene_extra

DEVICES = {"finger": "finger_camera", "fixed": "fixed_camera"}


@pytest.mark.parametrize("camera", ["finger", "fixed"])
def test_intrinsics_match_ground_truth(camera: str) -> None:
    run = camera_run(camera)
    device = DEVICES[camera]
    calib = load_camera_calibration(run.calibration_path, device, rig="sim", width_px=320, height_px=240)
    K, K_true = calib.intrinsics.K, ground_truth(device).intrinsics.K
    assert abs(K[0, 0] / K_true[0, 0] - 1.0) < 0.005, f"fx {K[0, 0]:.3f} vs true {K_true[0, 0]:.3f}"
    assert abs(K[1, 1] / K_true[1, 1] - 1.0) < 0.005, f"fy {K[1, 1]:.3f} vs true {K_true[1, 1]:.3f}"
    assert np.hypot(K[0, 2] - K_true[0, 2], K[1, 2] - K_true[1, 2]) < 2.0
    fit = run.result.intrinsics_fit
    assert fit is not None
    assert fit.rms_px < 0.5
    assert run.result.hand_eye.rms_reprojection_px < 0.5
    assert all(e < 0.5 for e in fit.per_view_rms_px.values())


def test_outlier_view_is_rejected_and_reported() -> None:
    views = camera_run("finger").result.views
    bad = views[3]
    rng = np.random.default_rng(1)
    noisy = dataclasses.replace(
        bad.detection, image_px=bad.detection.image_px + rng.normal(0.0, 3.0, (bad.detection.n_corners, 2))
    )
    corrupted = [*views[:3], dataclasses.replace(bad, detection=noisy), *views[4:]]
    result = calibrate_intrinsics(corrupted, 320, 240)
    assert list(result.rejected_rms_px) == [bad.index]
    assert result.rejected_rms_px[bad.index] > 1.0
    assert bad.index not in result.per_view_rms_px
    K_true = ground_truth("finger_camera").intrinsics.K
    assert abs(result.intrinsics.K[0, 0] / K_true[0, 0] - 1.0) < 0.005


def test_too_few_views_is_a_clear_error() -> None:
    views = camera_run("finger").result.views
    with pytest.raises(CalibrationError, match=r"5 views given, need at least 8; collect more views"):
        calibrate_intrinsics(views[:5], 320, 240)


def test_board_never_detected_is_a_clear_error() -> None:
    """The table board is in the scene, but the procedure looks for another board."""
    rig = open_calibration_rig("sim", 0, board_scene_extra(CAMERAS["finger"].board_placement))
    poses = camera_over_board_poses(OverBoardPlan(max_tilt_deg=10.0, max_roll_deg=5.0), 3, np.random.default_rng(0))
    with rig, pytest.raises(CalibrationError, match=r"board was never detected in \d views.*match the printed board"):
        poser = ArmPoser(rig)
        poser.set_home(poses[0])
        collect_views(
            poser,
            rig.finger_camera,
            FINGER_BOARD,
            poses,
            CollectionCriteria(min_views=3),
            ConsoleFeedback(Console(quiet=True)),
        )


def test_intrinsics_file_for_another_image_size_is_a_clear_error(tmp_path) -> None:
    k = camera_run("finger").result.intrinsics
    path = write_intrinsics_file(tmp_path / "finger_camera_intrinsics.json", "finger_camera", "sim", k, {}, {})
    assert np.allclose(load_intrinsics_file(path, "finger_camera", rig="sim", width_px=320, height_px=240).K, k.K)
    with pytest.raises(
        CalibrationError, match=r"intrinsics for 320x240 px but finger_camera is configured for 640x480"
    ):
        load_intrinsics_file(path, "finger_camera", rig="sim", width_px=640, height_px=480)
    with pytest.raises(CalibrationError, match=r"calibration of device 'finger_camera', not 'fixed_camera'"):
        load_intrinsics_file(path, "fixed_camera", rig="sim", width_px=320, height_px=240)
