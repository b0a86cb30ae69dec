"""The sim rig's ground-truth camera calibrations: written in the calibration file format,
reloaded through the checked loader, and equal to the live sim's camera poses."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pbhw.calibration.calibration_file import load_calibration
from pbhw.control.kinematics import ArmKinematics
from pbhw.errors import CalibrationError
from pbhw.franka_constants import FINGER_CAMERA, FIXED_CAMERA, FLANGE_SITE, Q_MAX_RAD, Q_MIN_RAD
from pbhw.rig import resolve_config
from pbhw.sensing.camera_view import load_camera_calibration
from pbhw.sensing.triangulation import TwoViewTriangulator
from pbhw.sim.camera_geometry import T_world_optical, camera_intrinsics
from pbhw.sim.ground_truth_calibration import METHOD, calibration_path, write_ground_truth_calibrations
from pbhw.sim.world import SimWorld


@pytest.fixture(scope="module")
def world() -> SimWorld:
    return SimWorld(resolve_config("sim"))


@pytest.fixture
def paths(world: SimWorld, tmp_path: Path) -> dict[str, Path]:
    return write_ground_truth_calibrations(tmp_path, world.model, world.config)


def test_files_are_stamped_and_sized(world: SimWorld, paths: dict[str, Path]) -> None:
    cfg = world.config
    assert set(paths) == {"finger_camera", "fixed_camera"}
    for device, cam_cfg, mjcf in (
        ("finger_camera", cfg.finger_camera, FINGER_CAMERA),
        ("fixed_camera", cfg.fixed_camera, FIXED_CAMERA),
    ):
        assert paths[device] == calibration_path(paths[device].parent, device)
        calib = load_calibration(paths[device], kind="camera", device=device, rig=cfg.kind, max_age_days=1.0)
        assert calib.method == METHOD == "sim_ground_truth"
        cam = load_camera_calibration(
            paths[device], device, rig=cfg.kind, width_px=cam_cfg.width_px, height_px=cam_cfg.height_px
        )
        expected = camera_intrinsics(world.model, mjcf, cam_cfg.width_px, cam_cfg.height_px)
        np.testing.assert_array_equal(cam.intrinsics.K, expected.K)
        np.testing.assert_array_equal(cam.intrinsics.dist, np.zeros(5))
        assert (cam.intrinsics.width_px, cam.intrinsics.height_px) == (cam_cfg.width_px, cam_cfg.height_px)
    assert load_camera_calibration(paths["finger_camera"], "finger_camera").mount == "flange"
    assert load_camera_calibration(paths["fixed_camera"], "fixed_camera").mount == "base"


def test_poses_match_the_live_sim_at_random_arm_poses(
    world: SimWorld, paths: dict[str, Path], kinematics: ArmKinematics
) -> None:
    finger = load_camera_calibration(paths["finger_camera"], "finger_camera", mount="flange")
    fixed = load_camera_calibration(paths["fixed_camera"], "fixed_camera", mount="base")
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.uniform(Q_MIN_RAD, Q_MAX_RAD)
        world.reset(q)
        T_base_finger = kinematics.pose(q, FLANGE_SITE) @ finger.T_mount_optical
        np.testing.assert_allclose(T_base_finger, T_world_optical(world, FINGER_CAMERA), rtol=0.0, atol=1e-9)
        np.testing.assert_allclose(fixed.T_mount_optical, T_world_optical(world, FIXED_CAMERA), rtol=0.0, atol=1e-9)


def test_nan_in_a_file_is_a_clear_error_at_load(paths: dict[str, Path], kinematics: ArmKinematics) -> None:
    path = paths["finger_camera"]
    data = json.loads(path.read_text())
    data["values"]["T_mount_optical_m"][0][3] = float("nan")
    path.write_text(json.dumps(data, allow_nan=True))  # writes the literal NaN
    with pytest.raises(CalibrationError, match="NaN"):
        load_camera_calibration(path, "finger_camera")
    with pytest.raises(CalibrationError, match="T_mount_optical_m"):
        TwoViewTriangulator.from_files(path, paths["fixed_camera"], kinematics)


def test_loader_rejects_swapped_or_mismatched_files(paths: dict[str, Path], kinematics: ArmKinematics) -> None:
    with pytest.raises(CalibrationError, match="device"):
        load_camera_calibration(paths["fixed_camera"], "finger_camera")
    with pytest.raises(CalibrationError, match="mount"):
        TwoViewTriangulator.from_files(
            paths["fixed_camera"], paths["fixed_camera"], kinematics, finger_device="fixed_camera"
        )
    with pytest.raises(CalibrationError, match="640x480"):
        load_camera_calibration(paths["finger_camera"], "finger_camera", width_px=640, height_px=480)
    with pytest.raises(CalibrationError, match="rig"):
        load_camera_calibration(paths["finger_camera"], "finger_camera", rig="bench")
    with pytest.raises(CalibrationError, match="no calibration file"):
        load_camera_calibration(paths["finger_camera"].with_name("missing.json"), "finger_camera")


def test_ground_truth_never_replaces_a_file(world: SimWorld, tmp_path: Path) -> None:
    """A calibration file already in the folder is never overwritten: writing all refuses
    (naming it) before writing anything; filling in writes only the missing camera."""
    from pbhw.sim.ground_truth_calibration import fill_missing_ground_truth_calibrations

    finger = calibration_path(tmp_path, "finger_camera")
    finger.write_text("calibrated elsewhere")
    with pytest.raises(CalibrationError, match=r"finger_camera\.json.*already there"):
        write_ground_truth_calibrations(tmp_path, world.model, world.config)
    assert not calibration_path(tmp_path, "fixed_camera").exists()
    written = fill_missing_ground_truth_calibrations(tmp_path, world.model, world.config)
    assert list(written) == ["fixed_camera"]
    assert finger.read_text() == "calibrated elsewhere"
    assert fill_missing_ground_truth_calibrations(tmp_path, world.model, world.config) == {}
