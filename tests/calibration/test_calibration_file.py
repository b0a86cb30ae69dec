"""The calibration file loader against malformed camera files: every bad or missing value is
refused with the key named and, for numbers, the valid range; nothing unknown passes."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pbhw.calibration.camera_calibration_io import load_intrinsics_file
from pbhw.errors import CalibrationError
from pbhw.sensing.camera_view import load_camera_calibration

W, H = 320, 240


def _valid() -> dict[str, Any]:
    """A plausible finger-camera calibration (what `pbhw calibrate handeye` writes)."""
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.03, 0.05]
    return {
        "format": "pbhw-calibration",
        "format_version": 1,
        "kind": "camera",
        "device": "finger_camera",
        "rig": "sim",
        "created_utc": "2026-12-20T07:00:00Z",
        "software_version": "0.1.0",
        "method": "charuco_hand_eye:park",
        "source": {"views": 24, "pose_seed": 0},
        "quality": {"rms_reprojection_px": 0.21, "hand_eye": {"consistency_mm": 0.4}, "std_px": [0.1, 0.1]},
        "values": {
            "width_px": W,
            "height_px": H,
            "K_px": [[277.1, 0.0, 160.2], [0.0, 277.3, 119.8], [0.0, 0.0, 1.0]],
            "dist": [-0.12, 0.05, 0.001, -0.0005, 0.01],
            "mount": "flange",
            "T_mount_optical_m": T.tolist(),
        },
    }


def _load(tmp_path: Path, data: dict[str, Any] | str) -> object:
    path = tmp_path / "finger_camera.json"
    path.write_text(data if isinstance(data, str) else json.dumps(data, allow_nan=True))
    return load_camera_calibration(path, "finger_camera", rig="sim", width_px=W, height_px=H, mount="flange")


def _with(path: str, value: Any) -> dict[str, Any]:
    """The valid file with the value at a dotted ``path`` replaced (``...`` deletes it)."""
    data = copy.deepcopy(_valid())
    *parents, last = path.split(".")
    node: Any = data
    for p in parents:
        node = node[int(p)] if isinstance(node, list) else node[p]
    if value is ...:
        del node[last]
    elif isinstance(node, list):
        node[int(last)] = value
    else:
        node[last] = value
    return data


def test_a_valid_file_loads(tmp_path: Path) -> None:
    calib = _load(tmp_path, _valid())
    assert calib.intrinsics.K[0, 0] == 277.1  # type: ignore[attr-defined]


@pytest.mark.parametrize("key", ["K_px", "dist", "T_mount_optical_m", "width_px", "height_px", "mount"])
def test_a_missing_value_is_named_as_missing(tmp_path: Path, key: str) -> None:
    """It used to read "expected shape (3, 3), got ()"."""
    with pytest.raises(CalibrationError, match=rf"missing key '{key}'"):
        _load(tmp_path, _with(f"values.{key}", ...))


@pytest.mark.parametrize(
    ("path", "value", "pattern"),
    [
        ("values.width_px", math.nan, r"'width_px' must be an integer in \[1, 65536\] px, got nan"),
        ("values.height_px", 240.5, r"'height_px' must be an integer in \[1, 65536\] px, got 240\.5"),
        ("values.width_px", True, r"'width_px' must be an integer .*got True"),
        ("values.width_px", 0, r"'width_px' must be an integer in \[1, 65536\] px, got 0"),
        ("format_version", True, r"'format_version' must be an integer, got True"),
        ("format_version", 1.0, r"'format_version' must be an integer, got 1\.0"),
        ("values.dist.0", 1e30, r"dist: k1 = 1e\+30 outside \[-100, 100\]"),
        ("values.dist.3", 0.5 + 1.0, r"dist: p2 = 1\.5 outside \[-1, 1\]"),
        ("values.dist", [0.0, 0.0, 0.0, 0.0], r"dist: expected 5 values \(k1, k2, p1, p2, k3\), got shape \(4,\)"),
        ("values.K_px.0.0", 1e-300, r"K_px: fx = 1e-300 px outside \[14, 18334\] px"),
        ("values.K_px.1.1", 1e9, r"K_px: fy = 1e\+09 px outside \[10, 13751\] px"),
        ("values.K_px.0.2", -5.0, r"K_px: cx = -5 px outside the image \[0, 320\] px"),
        ("values.K_px.2.0", 0.5, r"K_px: not a camera matrix"),
        ("values.K_px.0.0", True, r"K_px: must be numbers"),
        ("values.T_mount_optical_m.0.3", 50.0, r"T_mount_optical_m: the camera is 50\.0 m from its mount; at most 10"),
        ("values.K_px.1.1", math.nan, r"K_px: contains NaN or Inf"),
        ("quality.rms_reprojection_px", math.nan, r"quality\.rms_reprojection_px is NaN or Inf"),
        ("quality.hand_eye.consistency_mm", math.inf, r"quality\.hand_eye\.consistency_mm is NaN or Inf"),
        ("quality.std_px.1", math.nan, r"quality\.std_px\[1\] is NaN or Inf"),
        ("source.views", math.nan, r"source\.views is NaN or Inf"),
        ("values.focal_mm", 4.0, r"unknown key 'focal_mm' in values; valid keys: \['width_px', "),
        ("comment", "hello", r"unknown key 'comment'; valid keys: \['format', "),
    ],
)
def test_bad_values_are_refused_naming_the_key_and_range(tmp_path: Path, path: str, value: Any, pattern: str) -> None:
    with pytest.raises(CalibrationError, match=pattern):
        _load(tmp_path, _with(path, value))


def test_intrinsics_files_get_the_same_checks(tmp_path: Path) -> None:
    """``<device>_intrinsics.json`` (no mount) is read by the same value checks."""
    data = _valid()
    del data["values"]["mount"], data["values"]["T_mount_optical_m"]
    path = tmp_path / "finger_camera_intrinsics.json"
    path.write_text(json.dumps(data))
    k = load_intrinsics_file(path, "finger_camera", rig="sim", width_px=W, height_px=H)
    assert k.K[1, 1] == 277.3
    for key, value, pattern in (
        ("K_px", ..., r"missing key 'K_px'"),
        ("dist", [1e30, 0, 0, 0, 0], r"k1 = 1e\+30 outside"),
        ("width_px", math.nan, r"'width_px' must be an integer"),
        ("extra", 1, r"unknown key 'extra' in values"),
    ):
        bad = copy.deepcopy(data)
        if value is ...:
            del bad["values"][key]
        else:
            bad["values"][key] = value
        path.write_text(json.dumps(bad, allow_nan=True))
        with pytest.raises(CalibrationError, match=pattern):
            load_intrinsics_file(path, "finger_camera", rig="sim", width_px=W, height_px=H)
