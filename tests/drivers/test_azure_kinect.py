"""The Azure Kinect driver on the REAL recording in shared/data/azure-kinect (SOURCE.md there).

The reference values were produced by libk4a itself (pyk4a-bundle 1.5 in a separate
interpreter with numpy<2, ``PyK4APlayback`` on the same file): its decoded depth image and
colour bytes (hashes), its mode-specific intrinsics (``calibration.get_camera_matrix`` /
``get_distortion_coefficients``) and its depth-to-colour mapping of a few depth pixels
(``convert_2d_to_3d`` with the colour camera as target, then ``convert_3d_to_2d``).
"""

from __future__ import annotations

import hashlib
import importlib.util
import itertools
import os
import struct
import sys
from io import BytesIO
from pathlib import Path

import numpy as np
import pytest

from pbhw.drivers.azure_kinect import AzureKinectCamera, K4aPlaybackCamera, decode_jpeg_rgb
from pbhw.drivers.k4a_calibration import DepthRegistration, K4aCalibration
from pbhw.drivers.k4a_helper import helper_problem, read_helper_message
from pbhw.drivers.k4a_recording import K4aRecording
from pbhw.errors import DeviceError
from pbhw.interfaces import ExposureSettings

DATA = Path(__file__).resolve().parents[3] / "shared" / "data" / "azure-kinect"
if not DATA.exists():
    DATA = Path("/work/shared/data/azure-kinect")
RECORDING = DATA / "recording.mkv"
pytestmark = pytest.mark.skipif(not RECORDING.exists(), reason=f"the shared Kinect recording is missing at {DATA}")

# libk4a (pyk4a PyK4APlayback) on recording.mkv:
LIBK4A_TIMESTAMP_US = 800222  # colour and depth device timestamp of the capture
LIBK4A_DEPTH_SHA256_16 = "912df5eb8893c54b"  # depth image, uint16 little-endian bytes
LIBK4A_COLOR_SHA256_16 = "17d40c3d8495c985"  # the colour image's MJPG bytes
LIBK4A_DEPTH_VALID_PX, LIBK4A_DEPTH_MAX_MM = 281945, 3690
LIBK4A_COLOR_K = (611.7953491210938, 611.927001953125, 639.3043212890625, 365.8529052734375)  # fx fy cx cy
LIBK4A_COLOR_DIST = (0.33012130856513977, -2.489396572113037, -0.00016178244550246745, -0.00012944525224156678,
                     1.453670859336853, 0.20891207456588745, -2.302915096282959, 1.3751275539398193)  # fmt: skip
LIBK4A_DEPTH_K = (504.6076354980469, 504.7325134277344, 332.78106689453125, 348.8297119140625)
# depth pixel (u, v), depth [mm] -> point in the colour camera [mm] -> colour pixel (u, v)
LIBK4A_MAPPING = [
    ((320, 288), 1939, (-82.5965, -69.1168, 1955.8854), (613.458, 344.22)),
    ((100, 100), 763, (-454.2494, -384.5948, 802.6116), (280.423, 61.92)),
    ((500, 400), 1459, (471.9554, 276.6914, 1444.437), (841.954, 484.678)),
    ((200, 450), 254, (-101.5944, 72.4733, 252.3422), (387.788, 545.275)),
    ((30, 300), 633, (-469.8784, -17.4438, 640.3674), (174.277, 348.534)),
    ((450, 150), 2074, (485.847, -702.4194, 2146.4141), (779.874, 162.546)),
]


@pytest.fixture(scope="module")
def recording() -> K4aRecording:
    return K4aRecording(RECORDING)


@pytest.fixture(scope="module")
def calib(recording: K4aRecording) -> K4aCalibration:
    return K4aCalibration.from_json(recording.calibration_json, recording.color_resolution, recording.depth_mode)


def test_recording_layout(recording: K4aRecording) -> None:
    color, depth = recording.tracks["COLOR"], recording.tracks["DEPTH"]
    assert (color.fourcc, color.width_px, color.height_px) == ("MJPG", 1280, 720)
    assert (depth.fourcc, depth.width_px, depth.height_px) == ("b16g", 640, 576)
    assert color.frame_period_s == pytest.approx(0.2) and depth.frame_period_s == pytest.approx(0.2)  # 5 fps
    assert recording.color_resolution == "720p" and recording.depth_mode == "NFOV_UNBINNED"
    assert recording.tags["K4A_DEVICE_SERIAL_NUMBER"] == "001514394512"
    # The attachment is the same factory calibration as the shared calibration.json.
    shared = K4aCalibration.from_json((DATA / "calibration.json").read_text())
    np.testing.assert_allclose(shared.color.K, K4aCalibration.from_json(recording.calibration_json).color.K)


def test_frames_decode_as_libk4a_decodes_them(recording: K4aRecording) -> None:
    captures = list(recording.captures())
    assert len(captures) == 1  # the file holds one capture (and one IMU block)
    cap = captures[0]
    assert round(cap.time_s * 1e6) == LIBK4A_TIMESTAMP_US
    assert cap.depth_mm is not None and cap.color_jpeg is not None
    assert hashlib.sha256(cap.depth_mm.astype("<u2").tobytes()).hexdigest()[:16] == LIBK4A_DEPTH_SHA256_16
    assert hashlib.sha256(cap.color_jpeg).hexdigest()[:16] == LIBK4A_COLOR_SHA256_16
    valid = cap.depth_mm[cap.depth_mm > 0]
    assert valid.size == LIBK4A_DEPTH_VALID_PX and valid.max() == LIBK4A_DEPTH_MAX_MM  # mm, as libk4a reads it
    rgb = decode_jpeg_rgb(cap.color_jpeg)
    assert rgb is not None and rgb.shape == (720, 1280, 3)


def test_intrinsics_match_libk4a(calib: K4aCalibration) -> None:
    K = calib.color.K
    assert (K[0, 0], K[1, 1], K[0, 2], K[1, 2]) == pytest.approx(LIBK4A_COLOR_K, abs=1e-3)
    assert tuple(calib.color.dist_rational) == pytest.approx(LIBK4A_COLOR_DIST, abs=1e-9)
    Kd = calib.depth.K
    assert (Kd[0, 0], Kd[1, 1], Kd[0, 2], Kd[1, 2]) == pytest.approx(LIBK4A_DEPTH_K, abs=1e-3)
    intr = calib.color.intrinsics
    assert (intr.width_px, intr.height_px) == (1280, 720) and intr.dist.shape == (5,)
    assert calib.color.fit_error_px < 1.5  # the 5-term fit to the rational model over the image
    assert np.linalg.norm(calib.T_color_depth[:3, 3]) == pytest.approx(0.032, abs=0.002)  # ~32 mm baseline


def test_registration_maps_depth_pixels_as_libk4a(recording: K4aRecording, calib: K4aCalibration) -> None:
    depth_mm = next(recording.captures()).depth_mm
    assert depth_mm is not None
    reg = DepthRegistration(calib)
    p, idx = reg.points_color_m(depth_mm)
    uv = reg.project_px(p)
    depth_c = reg(depth_mm)
    for (u, v), z_mm, p_ref_mm, uv_ref in LIBK4A_MAPPING:
        assert depth_mm[v, u] == z_mm
        k = int(np.searchsorted(idx, v * 640 + u))
        np.testing.assert_allclose(p[k] * 1e3, p_ref_mm, atol=1e-2)
        np.testing.assert_allclose(uv[k], uv_ref, atol=1e-2)
        # The registered pixel holds the nearest of the surfaces that cover it: this point or a
        # neighbour of it on the same surface (a few mm at most).
        z_reg = depth_c[round(uv_ref[1]), round(uv_ref[0])]
        assert p_ref_mm[2] * 1e-3 - 0.005 < z_reg <= p_ref_mm[2] * 1e-3 + 1e-6
    assert depth_c.shape == (720, 1280) and depth_c.dtype == np.float32
    on = depth_c[depth_c > 0]
    assert on.min() > 0.1 and on.max() <= LIBK4A_DEPTH_MAX_MM * 1e-3 + 0.05 and on.size > 0.4 * depth_c.size


def test_playback_camera_serves_the_rgbd_interface(calib: K4aCalibration) -> None:
    cam = K4aPlaybackCamera(RECORDING, speed=20.0)  # 5 fps replayed 20x faster
    with cam:
        frames = [cam.wait_frame(-1, 5.0)]
        while len(frames) < 3:
            frames.append(cam.wait_frame(frames[-1].seq, 5.0))
        rgbd = cam.read_rgbd(max_age_s=5.0)
        assert cam.frame_period_s == pytest.approx(0.2)
        np.testing.assert_allclose(cam.intrinsics.K, calib.color.K)
        cam.lock_exposure(ExposureSettings(0.01, 1.0, 4000.0, True))
        assert cam.exposure().locked and "not applied" in cam.health().detail
    times = [f.time for f in frames]
    assert round(times[0] * 1e6) == LIBK4A_TIMESTAMP_US
    assert all(b > a for a, b in itertools.pairwise(times))  # looping keeps device time increasing
    assert np.diff(times) == pytest.approx(0.2 * np.diff([f.seq for f in frames]), abs=1e-9)
    assert rgbd.rgb.shape == (720, 1280, 3) and rgbd.depth_m.shape == (720, 1280)
    assert rgbd.host_time >= frames[0].host_time
    assert not cam.health().connected


def _message(header: dict, *payloads: bytes) -> bytes:
    import json

    h = json.dumps(header).encode()
    return struct.pack("<I", len(h)) + h + b"".join(payloads)


def test_helper_protocol_frames() -> None:
    depth = np.arange(6, dtype="<u2").reshape(2, 3)
    stream = BytesIO(
        _message({"type": "hello", "calibration_json": "{}", "serial": "X"})
        + _message(
            {
                "type": "capture",
                "color_ts_us": 5,
                "depth_ts_us": 5,
                "color_len": 3,
                "depth_len": 12,
                "depth_shape": [2, 3],
            },
            b"abc",
            depth.tobytes(),
        )
    )
    assert read_helper_message(stream)[0]["serial"] == "X"
    _, (color, raw) = read_helper_message(stream)
    assert color == b"abc" and np.array_equal(np.frombuffer(raw, "<u2").reshape(2, 3), depth)
    with pytest.raises(DeviceError, match="helper process ended"):
        read_helper_message(stream)


def test_helper_without_pyk4a_is_a_clear_error(tmp_path: Path) -> None:
    if importlib.util.find_spec("pyk4a") is None:
        problem = helper_problem(sys.executable)
        assert problem is not None and "pip install pyk4a-bundle" in problem
        with pytest.raises(DeviceError, match=r"failed to import.*pyk4a-bundle 'numpy<2'"):
            AzureKinectCamera(sys.executable).connect()
    with pytest.raises(DeviceError, match="no helper interpreter"):
        AzureKinectCamera(str(tmp_path / "no-python")).connect()
    assert "helper_python" in (helper_problem("") or "")


K4A_PYTHON = os.environ.get("PBHW_K4A_PYTHON", "")


@pytest.mark.skipif(
    not K4A_PYTHON, reason="set PBHW_K4A_PYTHON to an interpreter with `pip install pyk4a-bundle 'numpy<2'`"
)
def test_helper_process_with_libk4a_playback_matches_the_reader(recording: K4aRecording) -> None:
    cam = AzureKinectCamera(K4A_PYTHON, playback=str(RECORDING))
    with cam:
        rgbd = cam.wait_rgbd(-1, 30.0)
        assert cam.serial == "playback"
    mine = next(recording.captures())
    assert round(rgbd.time * 1e6) == LIBK4A_TIMESTAMP_US
    assert rgbd.depth_m.shape == (720, 1280)
    reg = DepthRegistration(K4aCalibration.from_json(recording.calibration_json))
    assert mine.depth_mm is not None
    np.testing.assert_array_equal(rgbd.depth_m, reg(mine.depth_mm))
