"""Build the bench rig: the real Franka, finger camera, Azure Kinect and sensor board from a
bench config (``pbhw/configs/bench.toml`` is the example), with the same callers as the sim rig.

``open_rig("bench")`` / ``open_rig("my_bench.toml")`` / ``pbhw eval --rig my_bench.toml``
reach :func:`build_bench_rig` (registered lazily as ``"bench"`` in :mod:`pbhw.rig`). Before
anything is built, :func:`bench_problems` checks what the rig needs on this machine and the
builder raises one :class:`BenchRigError` listing every missing piece (a vendor package, a
device node, an unreachable robot, a Kinect helper interpreter without pyk4a), so a bench that
is not ready says what to do rather than failing deep inside a driver.

The rig's devices share the host's monotonic clock. ``rig.kinematics`` is the same Pinocchio
model as in sim (the arm's MJCF); the arm's ``O_T_EE`` is set to the model's fingertip frame
(``F_T_EE`` from the model's ``flange`` and ``fingertip`` sites). Calibration files are read
from ``[bench] calibration_dir`` (relative paths from the working directory) as
``<device>.json``: ``finger_camera.json`` (intrinsics; without it the camera works but its
``intrinsics`` raise until calibrated) and ``board.json`` (reward sensors; without it the
readings use the sim sensor models, with a warning). The fixed camera's intrinsics are its
factory calibration.

Check a bench without building it: ``python -m pbhw.drivers.bench_rig my_bench.toml`` prints
``ready`` or the list of problems (exit status 1).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import socket
import sys
from pathlib import Path

import numpy as np

from pbhw.clock import MonotonicClock
from pbhw.control.kinematics import ArmKinematics
from pbhw.drivers.azure_kinect import AzureKinectCamera, K4aPlaybackCamera
from pbhw.drivers.franka_arm import FrankaArm
from pbhw.drivers.franka_backends import VENDOR_PACKAGES
from pbhw.drivers.k4a_calibration import COLOR_MODES
from pbhw.drivers.k4a_helper import helper_problem
from pbhw.drivers.uvc_camera import UvcCamera, camera_intrinsics_file
from pbhw.errors import ConfigError, DeviceError
from pbhw.franka_constants import EE_SITE, FLANGE_SITE, Q_READY_RAD, arm_model_path
from pbhw.interfaces import ExposureSettings, LedPattern, RgbdCamera, SensorBoard
from pbhw.rig import Rig
from pbhw.rig_config import RigConfig
from pbhw.samples import FloatArray

log = logging.getLogger(__name__)

LIBFRANKA_COMMAND_PORT = 1337  # libfranka's TCP command port on the robot
REACH_TIMEOUT_S = 1.0


class BenchRigError(DeviceError):
    """The bench rig cannot be built on this machine; ``problems`` lists what is missing."""

    def __init__(self, problems: list[str]) -> None:
        lines = "\n".join(f"  - {p}" for p in problems)
        super().__init__(f"the bench rig cannot be built on this machine:\n{lines}")
        self.problems = problems


def _robot_reachable(host: str, timeout_s: float = REACH_TIMEOUT_S) -> str | None:
    """Why ``host`` does not take a TCP connection on libfranka's port (None: it does). A
    refused, unroutable or silent address is caught here; behind a proxy that accepts every
    connection the check passes and libfranka's own connect reports the failure."""
    try:
        with socket.create_connection((host, LIBFRANKA_COMMAND_PORT), timeout=timeout_s):
            return None
    except OSError as exc:
        return (
            f"arm: robot {host} does not answer on libfranka's port {LIBFRANKA_COMMAND_PORT} ({exc}); check "
            "[bench.arm] robot_ip, the network cable and that FCI is activated in Desk"
        )


def _device_node(path: str) -> bool:
    return "://" in path or Path(path).exists()


def bench_problems(config: RigConfig, *, check_robot: bool = True) -> list[str]:
    """Everything the bench rig of ``config`` lacks on this machine (empty: ready to build)."""
    b = config.bench
    problems = []
    module, extra = VENDOR_PACKAGES[b.arm.backend]
    try:
        importlib.import_module(module)
    except ImportError as exc:
        problems.append(
            f"arm: the {b.arm.backend!r} backend needs the {b.arm.backend} package ({exc}): pip install 'pbhw[{extra}]'"
        )
    if check_robot:
        problem = _robot_reachable(b.arm.robot_ip)
        if problem:
            problems.append(problem)
    if not _device_node(b.finger_camera.device):
        problems.append(f"finger_camera: no V4L2 device {b.finger_camera.device} (v4l2-ctl --list-devices lists them)")
    fc = b.fixed_camera
    if fc.playback:
        if not Path(fc.playback).is_file():
            problems.append(f"fixed_camera: no recording at [bench.fixed_camera] playback = {fc.playback!r}")
    else:
        problem = helper_problem(fc.helper_python)
        if problem:
            problems.append(f"fixed_camera: {problem}")
    if b.board.link == "serial" and not _device_node(b.board.port):
        problems.append(f"board: no serial port {b.board.port} (ls /dev/serial/by-id/)")
    return problems


def _check_sizes(config: RigConfig) -> None:
    fc = config.bench.fixed_camera
    if not fc.playback:
        w, h = COLOR_MODES[fc.color_resolution][2]
        got = (config.fixed_camera.width_px, config.fixed_camera.height_px)
        if got != (w, h):
            raise ConfigError(
                "fixed_camera.width_px", f"{got[0]}x{got[1]} px, but colour mode {fc.color_resolution} gives {w}x{h} px"
            )
        if config.fixed_camera.rate_Hz not in (5.0, 15.0, 30.0):
            raise ConfigError(
                "fixed_camera.rate_Hz", f"{config.fixed_camera.rate_Hz}: an Azure Kinect runs at 5, 15 or 30"
            )
    rate = config.board.sample_rate_Hz
    if not (float(rate).is_integer() and 1 <= rate <= 200):
        raise ConfigError("board.sample_rate_Hz", f"{rate} Hz: the board streams a whole rate of 1..200 Hz")


def flange_to_fingertip(kinematics: ArmKinematics) -> FloatArray:
    """``F_T_EE``: the model's fingertip frame in its flange frame (4, 4) [m]."""
    q = np.asarray(Q_READY_RAD, dtype=float)
    return np.linalg.inv(kinematics.pose(q, FLANGE_SITE)) @ kinematics.pose(q, EE_SITE)


def _fixed_camera(config: RigConfig, clock: MonotonicClock) -> RgbdCamera:
    fc, cam = config.bench.fixed_camera, config.fixed_camera
    if fc.playback:
        return K4aPlaybackCamera(fc.playback, clock=clock)
    exposure = ExposureSettings(cam.exposure_s, gain=128.0, white_balance_K=4500.0, locked=False)
    return AzureKinectCamera(
        fc.helper_python, serial=fc.serial, color_resolution=fc.color_resolution, depth_mode=fc.depth_mode,
        rate_Hz=cam.rate_Hz, exposure=exposure, clock=clock,
    )  # fmt: skip


def _board(config: RigConfig, calib_dir: Path, clock: MonotonicClock) -> SensorBoard:
    b, bc = config.bench.board, config.board
    calib = calib_dir / "board.json"
    if not calib.exists():
        log.warning("board: no %s; reward readings use the sim sensor models until `pbhw calibrate reward`", calib)
    pattern = LedPattern(period_s=bc.led_period_s, duty=bc.led_duty, pseudo_random=bc.led_pseudo_random)
    rate, cal = int(bc.sample_rate_Hz), (calib if calib.exists() else None)
    if b.link == "can":
        from pbhw.drivers.sensor_board_can import CanSensorBoard

        return CanSensorBoard(
            b.can_channel, b.can_interface, cal, sample_rate_Hz=rate, led_pattern=pattern, clock=clock
        )
    from pbhw.drivers.sensor_board_serial import SerialSensorBoard

    return SerialSensorBoard(b.port, cal, sample_rate_Hz=rate, led_pattern=pattern, clock=clock)


def build_bench_rig(config: RigConfig, *, check_robot: bool = True) -> Rig:
    """The bench rig of ``config`` (not yet connected); BenchRigError listing what is missing."""
    _check_sizes(config)
    problems = bench_problems(config, check_robot=check_robot)
    if problems:
        raise BenchRigError(problems)
    clock = MonotonicClock()
    kinematics = ArmKinematics(arm_model_path(), task_damping=config.control.damping_lambda)
    calib_dir = Path(config.bench.calibration_dir)
    fcfg, fb = config.finger_camera, config.bench.finger_camera
    intrinsics_file = calib_dir / "finger_camera.json"
    intrinsics = None
    if intrinsics_file.exists():
        intrinsics = camera_intrinsics_file(str(intrinsics_file), "finger_camera", fcfg.width_px, fcfg.height_px)
    finger = UvcCamera(
        fb.device, fcfg.width_px, fcfg.height_px, fcfg.rate_Hz, fourcc=fb.fourcc,
        exposure=ExposureSettings(fcfg.exposure_s, fb.gain, fb.white_balance_K, locked=fb.lock_exposure),
        intrinsics=intrinsics, clock=clock,
    )  # fmt: skip
    arm = FrankaArm(config.arm, config.bench.arm, F_T_EE=flange_to_fingertip(kinematics), clock=clock)
    return Rig(
        config=config,
        clock=clock,
        kinematics=kinematics,
        arm=arm,
        finger_camera=finger,
        fixed_camera=_fixed_camera(config, clock),
        board=_board(config, calib_dir, clock),
    )


def main(argv: list[str] | None = None) -> int:
    """Print whether the bench of a config is ready on this machine (exit 1 if not)."""
    from pbhw.rig import resolve_config

    ap = argparse.ArgumentParser(description="check what a bench rig needs on this machine")
    ap.add_argument("config", help="bench rig config file (or 'bench' for the shipped example)")
    ap.add_argument("--no-robot", action="store_true", help="skip the robot's network check")
    args = ap.parse_args(argv)
    try:
        config = resolve_config(args.config)
        _check_sizes(config)
    except ConfigError as exc:
        print(f"config: {exc}", file=sys.stderr)
        return 2
    problems = bench_problems(config, check_robot=not args.no_robot)
    print("ready" if not problems else str(BenchRigError(problems)))
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
