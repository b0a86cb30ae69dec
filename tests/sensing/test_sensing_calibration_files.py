"""The sensing pipeline's camera calibration files on the sim rig: it takes only the files that
are missing from the simulator's ground truth, uses those that are there as they are, never
writes into the folder (a run fingerprints its files), and says which it filled in."""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

import pbhw.sim  # noqa: F401  (MUJOCO_GL=egl before mujoco is used)
from pbhw.calibration.calibration_file import CameraCalibration, calibration_path, camera_from_file, write_calibration
from pbhw.rig import Rig, open_rig
from pbhw.samples import CameraIntrinsics
from pbhw.sensing.pipeline import SensingPipeline
from pbhw.sim.ground_truth_calibration import METHOD, ground_truth_calibration_files


@pytest.fixture(scope="module")
def rig() -> Iterator[Rig]:
    with open_rig("sim", task="open_cap", seed=0) as r:
        yield r


def _calibrated_finger_file(rig: Rig, directory: Path) -> bytes:
    """Write a 'calibrated' finger_camera.json (as `pbhw calibrate handeye` would: its own
    method and a focal length 0.4 % off the truth) and return its bytes."""
    assert rig.world is not None
    truth = ground_truth_calibration_files(rig.world.model, rig.config)["finger_camera"]
    cam = camera_from_file(truth)
    K = cam.intrinsics.K.copy()
    K[0, 0] *= 1.004
    k = cam.intrinsics
    measured = CameraCalibration(CameraIntrinsics(k.width_px, k.height_px, K, k.dist), cam.mount, cam.T_mount_optical)
    calib = dataclasses.replace(
        truth, method="charuco_hand_eye:park", values=measured.to_values(), quality={"rms_reprojection_px": 0.21}
    )
    path = write_calibration(calibration_path(directory, "finger_camera"), calib)
    return path.read_bytes()


def test_a_calibrated_file_is_kept_and_only_the_missing_one_is_filled(
    rig: Rig, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """With only the hand-eye result in the folder (`pbhw calibrate handeye` alone), the
    pipeline uses it as it is, takes the fixed camera's from ground truth, says so, and
    leaves the folder as it was."""
    finger_bytes = _calibrated_finger_file(rig, tmp_path)
    with caplog.at_level(logging.INFO, logger="pbhw.sensing.pipeline"):
        pipeline = SensingPipeline(rig, tmp_path)
    assert calibration_path(tmp_path, "finger_camera").read_bytes() == finger_bytes
    assert sorted(p.name for p in tmp_path.iterdir()) == ["finger_camera.json"]  # nothing written
    assert pipeline.calibration_filled == ("fixed_camera.json",)
    # The pipeline triangulates with the calibrated focal length, and the fixed camera's truth.
    assert rig.world is not None
    truth = ground_truth_calibration_files(rig.world.model, rig.config)
    finger_truth = camera_from_file(truth["finger_camera"])
    assert pipeline.triangulator.finger.intrinsics.K[0, 0] == pytest.approx(1.004 * finger_truth.intrinsics.K[0, 0])
    fixed_truth = camera_from_file(truth["fixed_camera"])
    np.testing.assert_array_equal(pipeline.triangulator.fixed_view.intrinsics.K, fixed_truth.intrinsics.K)
    assert any("fixed_camera.json" in r.getMessage() and METHOD in r.getMessage() for r in caplog.records)
    assert not any("finger_camera.json" in r.getMessage() for r in caplog.records)


def test_nothing_is_filled_or_touched_when_both_files_are_there(rig: Rig, tmp_path: Path) -> None:
    finger_bytes = _calibrated_finger_file(rig, tmp_path)
    assert rig.world is not None
    fixed = write_calibration(
        calibration_path(tmp_path, "fixed_camera"),
        ground_truth_calibration_files(rig.world.model, rig.config)["fixed_camera"],
    )
    fixed_bytes, fixed_mtime = fixed.read_bytes(), fixed.stat().st_mtime_ns
    again = SensingPipeline(rig, tmp_path)
    assert again.calibration_filled == ()
    assert calibration_path(tmp_path, "finger_camera").read_bytes() == finger_bytes
    assert fixed.read_bytes() == fixed_bytes and fixed.stat().st_mtime_ns == fixed_mtime


def test_an_empty_folder_gets_both_from_ground_truth_and_stays_empty(rig: Rig, tmp_path: Path) -> None:
    pipeline = SensingPipeline(rig, tmp_path)
    assert pipeline.calibration_filled == ("finger_camera.json", "fixed_camera.json")
    assert list(tmp_path.iterdir()) == []
    np.testing.assert_array_equal(pipeline.triangulator.finger.intrinsics.dist, 0.0)
