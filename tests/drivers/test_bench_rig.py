"""The bench rig: its shipped example config, validation of the bench fields, the clear error
when a bench is not ready (what is missing, all at once), and a bench rig built from the real
drivers where the machine has what they need: the arm on the pylibfranka TEST DOUBLE of
test_franka_arm.py, the fixed camera replaying the real Kinect recording."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from test_franka_arm import O_T_FLANGE, FakePylibfranka

from pbhw.drivers import bench_rig
from pbhw.drivers.azure_kinect import K4aPlaybackCamera
from pbhw.drivers.bench_rig import BenchRigError, build_bench_rig, flange_to_fingertip
from pbhw.drivers.franka_arm import FrankaArm
from pbhw.drivers.uvc_camera import UvcCamera
from pbhw.errors import ConfigError
from pbhw.rig import open_rig, resolve_config
from pbhw.rig_config import RigConfig, default_config_path, load_rig_config, rig_config_from_dict

RECORDING = Path("/work/shared/data/azure-kinect/recording.mkv")
for parent in Path(__file__).resolve().parents:
    if (parent / "shared/data/azure-kinect/recording.mkv").exists():
        RECORDING = parent / "shared/data/azure-kinect/recording.mkv"
        break


def bench_dict(**bench: dict) -> dict:
    tables = {"arm": {"robot_ip": "172.16.0.2"}}
    tables.update(bench)
    return {"kind": "bench", "fixed_camera": {"width_px": 1280, "height_px": 720, "rate_Hz": 5.0}, "bench": tables}


def test_shipped_bench_config_loads_with_documented_fields() -> None:
    config = resolve_config("bench")
    assert config.kind == "bench" and config.bench.arm.robot_ip == "172.16.0.2"
    assert config.bench.arm.backend == "pylibfranka" and config.bench.board.link == "serial"
    assert (config.fixed_camera.width_px, config.fixed_camera.height_px, config.fixed_camera.rate_Hz) == (
        1280,
        720,
        5.0,
    )
    assert (config.sensing.images_Hz, config.sensing.force_Hz) == (5.0, 30.0)  # the paper's bench rates
    assert load_rig_config(default_config_path("sim")).bench.arm.robot_ip == ""  # sim needs no bench table


@pytest.mark.parametrize(
    ("change", "field", "says"),
    [
        ({"arm": {"robot_ip": "172.16.0.2 x"}}, "bench.arm.robot_ip", "not an IPv4 address or host name"),
        (
            {"arm": {"robot_ip": "h", "backend": "franky"}},
            "bench.arm.backend",
            "not one of ['pylibfranka', 'panda-python']",
        ),
        ({"arm": {"robot_ip": "h", "load_mass_kg": 5.0}}, "bench.arm.load_mass_kg", "out of range [0.0, 3.0]"),
        ({"arm": {"robot_ip": "h", "robot_ip_addr": "x"}}, "bench.arm.robot_ip_addr", "did you mean 'robot_ip'"),
        ({"board": {"link": "usb"}}, "bench.board.link", "not one of ['serial', 'can']"),
        ({"fixed_camera": {"depth_mode": "NFOV"}}, "bench.fixed_camera.depth_mode", "not one of"),
        ({"arm": {}}, "bench.arm.robot_ip", "missing"),
    ],
)
def test_bad_bench_values_name_the_field_and_range(change: dict, field: str, says: str) -> None:
    with pytest.raises(ConfigError) as info:
        rig_config_from_dict(bench_dict(**change))
    assert info.value.field == field and says in str(info.value)


def test_sizes_that_the_kinect_cannot_deliver_are_refused() -> None:
    data = bench_dict()
    data["fixed_camera"]["width_px"] = 640
    with pytest.raises(ConfigError, match=r"fixed_camera\.width_px: 640x720 px, but colour mode 720p gives 1280x720"):
        build_bench_rig(rig_config_from_dict(data), check_robot=False)


def unready_bench(tmp_path: Path) -> Path:
    """The shipped example with every device absent and the robot at an address that refuses."""
    text = default_config_path("bench").read_text()
    text = text.replace('robot_ip = "172.16.0.2"', 'robot_ip = "127.0.0.1"')
    text = text.replace('"/dev/video0"', f'"{tmp_path}/video0"').replace('"/dev/ttyACM0"', f'"{tmp_path}/ttyACM0"')
    text = text.replace('".venv-k4a/bin/python"', f'"{tmp_path}/k4a/python"')
    path = tmp_path / "bench.toml"
    path.write_text(text)
    return path


def test_open_rig_on_a_machine_without_the_bench_lists_what_is_missing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "pylibfranka", None)  # as on a machine without the extra
    with pytest.raises(BenchRigError) as info:
        open_rig(str(unready_bench(tmp_path)))
    problems = info.value.problems
    assert len(problems) == 5, problems
    message = str(info.value)
    assert "pip install 'pbhw[bench-fr3]'" in message
    assert "robot 127.0.0.1 does not answer on libfranka's port 1337" in message
    assert f"no V4L2 device {tmp_path}/video0" in message
    assert f"helper_python '{tmp_path}/k4a/python' does not exist" in message
    assert f"no serial port {tmp_path}/ttyACM0" in message


@pytest.mark.skipif(not RECORDING.exists(), reason="the shared Kinect recording is missing")
def test_bench_rig_from_the_real_drivers(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    fake = FakePylibfranka()
    monkeypatch.setitem(sys.modules, "pylibfranka", fake)  # the TEST DOUBLE stands in for the binding
    (tmp_path / "video0").touch()
    config: RigConfig = rig_config_from_dict(
        bench_dict(
            arm={"robot_ip": "172.16.0.2", "realtime": False},
            finger_camera={"device": str(tmp_path / "video0")},
            fixed_camera={"playback": str(RECORDING)},
            board={"port": "loop://"},
            calibration_dir=str(tmp_path / "calib"),
        )
    )
    rig = build_bench_rig(config, check_robot=False)
    assert rig.world is None and rig.backends == ()
    assert isinstance(rig.arm, FrankaArm) and isinstance(rig.finger_camera, UvcCamera)
    assert isinstance(rig.fixed_camera, K4aPlaybackCamera)
    with rig.arm:
        state = rig.arm.read_state()
        F_T_EE = flange_to_fingertip(rig.kinematics)
        np.testing.assert_allclose(state.O_T_EE, O_T_FLANGE @ F_T_EE, atol=1e-9)  # the model's fingertip
        q = state.q  # the transform is rigid: the same at any configuration
        np.testing.assert_allclose(
            np.linalg.inv(rig.kinematics.pose(q, "flange")) @ rig.kinematics.pose(q, "fingertip"), F_T_EE, atol=1e-12
        )
        assert fake.robot.settings["collision"][0] == list(config.arm.collision_torque_threshold_Nm)
    with rig.fixed_camera:
        rgbd = rig.fixed_camera.wait_rgbd(-1, 10.0)
        assert rgbd.rgb.shape == (720, 1280, 3) and rgbd.depth_m.max() > 0.2
    assert bench_rig.bench_problems(config, check_robot=False) == []


def test_check_command_reports_the_same_problems(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "pylibfranka", None)
    assert bench_rig.main([str(unready_bench(tmp_path)), "--no-robot"]) == 1
    out = capsys.readouterr().out
    assert out.startswith("the bench rig cannot be built on this machine") and out.count("\n  - ") == 4
    assert bench_rig.main([str(Path(__file__))]) == 2  # not a config file
    assert "neither a rig kind" in capsys.readouterr().err
