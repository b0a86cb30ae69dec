"""The rig configuration: what a sim or bench rig is made of, validated on load.

Defaults are the paper's rates and Franka's limits. Units are part of every field name.
``pbhw/configs/sim.toml`` is the shipped sim rig; a bench rig file uses the same schema.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from pbhw.config import check, from_dict, load_toml, param
from pbhw.errors import ConfigError
from pbhw.franka_constants import TAU_MAX_NM
from pbhw.tasks import TASKS

RIG_KINDS = ("sim", "bench")
FAULT_DEVICES = ("arm", "finger_camera", "fixed_camera", "board")
FAULT_KINDS = ("drop", "late", "freeze", "disconnect", "reflex", "board_reset", "cable_pull", "garbage")
BOARD_TRANSPORTS = ("lockstep", "wire")
"""How the sim rig serves ``rig.board``: ``lockstep`` (the sample-level mock, stepped with the
world, bit-reproducible) or ``wire`` (the real serial driver on a pty to the wire-level mock,
which runs in its own thread, not in step with the world: not bit-reproducible; see
pbhw.sim.wire_board_rig)."""


@dataclass(frozen=True)
class ArmConfig:
    control_period_s: float = param(1e-3, bounds=(1e-4, 1e-2), doc="torque loop period")
    # libfranka's setCollisionBehavior thresholds: beyond these the robot's reflex stops it.
    collision_torque_threshold_Nm: tuple[float, ...] = param(
        (40.0, 40.0, 36.0, 36.0, 16.0, 14.0, 12.0), bounds=(0.1, 200.0), length=7, doc="per joint"
    )
    collision_force_threshold_N: float = param(60.0, bounds=(1.0, 500.0), doc="EE force reflex")
    tau_J_noise_std_Nm: float = param(0.05, bounds=(0.0, 5.0), doc="joint torque sensor noise")
    tau_ext_noise_std_Nm: float = param(0.05, bounds=(0.0, 5.0), doc="external torque estimate noise")
    tau_ext_filter_cutoff_Hz: float = param(30.0, bounds=(0.1, 500.0), doc="estimate low-pass")
    q_noise_std_rad: float = param(1e-5, bounds=(0.0, 1e-2), doc="encoder noise")


@dataclass(frozen=True)
class CameraConfig:
    width_px: int = param(320, bounds=(16, 4096))
    height_px: int = param(240, bounds=(16, 4096))
    rate_Hz: float = param(33.0, bounds=(0.1, 240.0), doc="frame rate")
    exposure_s: float = param(0.005, bounds=(1e-5, 0.5), doc="exposure time")
    depth: bool = param(False, doc="also render registered depth")
    noise_std: float = param(2.0, bounds=(0.0, 50.0), doc="pixel noise in 8-bit counts")
    frame_jitter_frac: float = param(
        0.0, bounds=(0.0, 0.5), doc="sim: each frame interval perturbed uniformly by +-this fraction of the period"
    )
    # sim, finger camera only: the near-field red light of the finger LED (see pbhw.sim.mock_camera).
    led_gain_counts: float = param(
        250.0, bounds=(0.0, 255.0), doc="sim: red added at the skin (at image_gain 1), 8-bit counts"
    )
    image_gain: float = param(
        1.0, bounds=(0.05, 4.0), doc="sim: brightness of the scene relative to the render (exposure x gain)"
    )
    led_falloff_m: float = param(0.0035, bounds=(1e-4, 0.05), doc="sim: e-folding distance from the skin")
    led_range_m: float = param(0.015, bounds=(1e-3, 0.1), doc="sim: no LED light beyond this distance from the skin")


@dataclass(frozen=True)
class BoardConfig:
    sample_rate_Hz: float = param(100.0, bounds=(1.0, 1000.0), doc="reward-sensor rate")
    led_period_s: float = param(0.1, bounds=(0.002, 10.0), doc="LED blink period (on+off)")
    led_duty: float = param(0.5, bounds=(0.05, 0.95), doc="LED on fraction")
    led_pseudo_random: bool = param(False, doc="pseudo-random half periods")
    clock_offset_s: float = param(12.5, bounds=(-1e6, 1e6), doc="board clock minus host clock")
    clock_drift_ppm: float = param(30.0, bounds=(-1000.0, 1000.0), doc="board clock drift")
    led_jitter_frac: float = param(
        0.0, bounds=(0.0, 0.5), doc="sim: each LED half period perturbed uniformly by +-this fraction"
    )
    transport: str = param(
        "lockstep", choices=BOARD_TRANSPORTS, doc="sim: lockstep sample mock, or the serial driver on a pty (wire)"
    )
    wire_codec: str = param("c", choices=("c", "python"), doc="sim wire: frames by the firmware's C code or Python")

    def __post_init__(self) -> None:
        # The wire protocol's START carries a whole rate of 1..200 Hz (firmware/PROTOCOL.md).
        rate = self.sample_rate_Hz
        if self.transport == "wire" and not (float(rate).is_integer() and 1 <= rate <= 200):
            raise ConfigError("board.sample_rate_Hz", f"{rate} Hz: the wire transport needs a whole rate of 1..200 Hz")


@dataclass(frozen=True)
class SafetyConfig:
    torque_limit_Nm: tuple[float, ...] = param(tuple(TAU_MAX_NM), bounds=(0.0, 87.0), length=7)
    rate_limit_Nm_per_tick: float = param(0.99, bounds=(0.01, 1.0), doc="< Franka's 1 Nm/ms")
    joint_margin_rad: float = param(0.15, bounds=(0.0, 0.5), doc="soft zone inside joint limits")
    joint_limit_stiffness_Nm_per_rad: float = param(60.0, bounds=(0.0, 1000.0))
    joint_limit_damping_Nm_s_per_rad: float = param(4.0, bounds=(0.0, 100.0))
    workspace_min_m: tuple[float, ...] = param((0.15, -0.45, 0.02), bounds=(-2.0, 2.0), length=3)
    workspace_max_m: tuple[float, ...] = param((0.80, 0.45, 0.75), bounds=(-2.0, 2.0), length=3)
    workspace_stiffness_N_per_m: float = param(1500.0, bounds=(0.0, 1e5))
    workspace_damping_N_s_per_m: float = param(60.0, bounds=(0.0, 1e4))
    contact_force_limit_N: float = param(35.0, bounds=(0.5, 200.0), doc="stop above this")
    watchdog_timeout_s: float = param(0.02, bounds=(0.001, 1.0), doc="max command age")
    stop_damping_Nm_s_per_rad: float = param(8.0, bounds=(0.0, 100.0), doc="braking when stopped")
    joint_velocity_fraction: float = param(
        0.8, bounds=(0.1, 1.0), doc="brake joints faster than this fraction of Franka's dq_max"
    )
    joint_velocity_damping_Nm_s_per_rad: float = param(20.0, bounds=(0.0, 200.0), doc="braking above it")

    def __post_init__(self) -> None:
        for i, (lo, hi) in enumerate(zip(self.workspace_min_m, self.workspace_max_m, strict=True)):
            if lo >= hi:
                raise ConfigError(f"safety.workspace_min_m[{i}]", f"{lo} must be < workspace_max_m[{i}] = {hi}")
        for i, (lim, franka) in enumerate(zip(self.torque_limit_Nm, TAU_MAX_NM, strict=True)):
            if lim > franka:
                raise ConfigError(f"safety.torque_limit_Nm[{i}]", f"{lim} exceeds Franka's {franka} Nm")


@dataclass(frozen=True)
class ControlConfig:
    """Operational-space control gains (see pbhw.control.osc)."""

    orientation_kp_per_s2: float = param(400.0, bounds=(0.0, 1e4), doc="orientation stiffness")
    orientation_kd_per_s: float = param(40.0, bounds=(0.0, 1e3))
    nullspace_kp_per_s2: float = param(25.0, bounds=(0.0, 1e3), doc="posture stiffness")
    nullspace_kd_per_s: float = param(10.0, bounds=(0.0, 1e3))
    damping_lambda: float = param(1e-3, bounds=(0.0, 1.0), doc="damping of the operational-space inertia inverse")
    max_accel_m_s2: float = param(20.0, bounds=(0.1, 200.0), doc="clip of the commanded accel")
    reach_kp_per_s2: float = param(400.0, bounds=(1.0, 1e4), doc="demo target stiffness")
    reach_kd_per_s: float = param(40.0, bounds=(0.1, 1e3))
    force_filter_cutoff_Hz: float = param(20.0, bounds=(0.1, 500.0), doc="f_c low-pass")
    coulomb_compensation: float = param(
        1.0, bounds=(0.0, 1.5), doc="fraction of the model's joint Coulomb friction fed forward (0: none)"
    )
    friction_lookahead_s: float = param(0.02, bounds=(0.0, 1.0), doc="how far ahead the friction's direction is taken")
    friction_velocity_eps_rad_s: float = param(0.01, bounds=(1e-4, 1.0), doc="tanh width of the friction's sign")


@dataclass(frozen=True)
class SensingConfig:
    """Rates of the blending state's features (paper: images 33 Hz / force 100 Hz in sim,
    5 Hz / 30 Hz on the bench)."""

    images_Hz: float = param(33.0, bounds=(0.1, 240.0), doc="image features (boxes, p_c, g_obj)")
    force_Hz: float = param(100.0, bounds=(1.0, 1000.0), doc="force feature f_c")
    stale_after_periods: float = param(3.0, bounds=(1.0, 100.0), doc="an entry older than this many periods is stale")
    box_noise_px: float = param(1.0, bounds=(0.05, 50.0), doc="box-centre noise for triangulation covariance")
    match_tolerance_s: float = param(0.015, bounds=(0.0, 1.0), doc="max finger/fixed frame time difference")


@dataclass(frozen=True)
class FaultConfig:
    """One injected fault (for tests): on ``device``, of ``kind``, from ``start_s``.

    kinds: drop (samples lost with ``probability``), late (samples delayed by ``delay_s``),
    freeze (a camera repeats its last frame), disconnect (the device goes away), reflex (the
    arm's reflex fires); on the wire board only (``[board] transport = "wire"``): board_reset
    (the board is powered off for ``duration_s``, then boots: clock and counters restart) and
    cable_pull (the pty and its link vanish for ``duration_s``, then a new one appears) and
    garbage (noise on the serial line: each byte the board sends has one bit flipped with
    ``probability``).
    """

    device: str = param(choices=FAULT_DEVICES)
    kind: str = param(choices=FAULT_KINDS)
    start_s: float = param(0.0, bounds=(0.0, 1e6))
    duration_s: float = param(1e9, bounds=(0.0, 1e9))
    probability: float = param(1.0, bounds=(0.0, 1.0))
    delay_s: float = param(0.0, bounds=(0.0, 10.0))


FRANKA_BACKENDS = ("pylibfranka", "panda-python")
"""Vendor bindings of the bench arm: ``pylibfranka`` (libfranka >= 0.10: the Franka Research 3)
or ``panda-python`` (its bundled libfranka 0.9.2: the Panda / FER, robot server version 5)."""
BOARD_LINKS = ("serial", "can")


@dataclass(frozen=True)
class BenchArmConfig:
    """The real Franka (see pbhw.drivers.franka_arm)."""

    robot_ip: str = param("", doc="the robot's FCI address (IPv4 or host name), e.g. 172.16.0.2; required on a bench")
    backend: str = param("pylibfranka", choices=FRANKA_BACKENDS, doc="vendor binding: FR3 or Panda (FER)")
    realtime: bool = param(True, doc="require real-time scheduling (PREEMPT_RT kernel); false only for dry runs")
    collision_moment_threshold_Nm: float = param(25.0, bounds=(1.0, 100.0), doc="EE moment reflex, per axis")
    load_mass_kg: float = param(0.0, bounds=(0.0, 3.0), doc="payload beyond Desk's end-effector setting")
    load_com_m: tuple[float, ...] = param((0.0, 0.0, 0.0), bounds=(-0.5, 0.5), length=3, doc="in the flange frame")
    load_inertia_kg_m2: tuple[float, ...] = param(
        (0.0,) * 9, bounds=(-1.0, 1.0), length=9, doc="about the payload's centre of mass, column-major 3x3"
    )
    state_timeout_s: float = param(0.1, bounds=(0.002, 5.0), doc="read_state gives up waiting after this")

    def __post_init__(self) -> None:
        host = self.robot_ip
        labels_ok = all(part and len(part) <= 63 for part in host.split("."))
        if host and not (labels_ok and all(c.isalnum() or c in ".-" for c in host)):
            raise ConfigError("bench.arm.robot_ip", f"{host!r} is not an IPv4 address or host name (e.g. 172.16.0.2)")


@dataclass(frozen=True)
class BenchFingerCameraConfig:
    """The finger camera on V4L2 (see pbhw.drivers.uvc_camera); size, rate and exposure time
    come from ``[finger_camera]``."""

    device: str = param("/dev/video0", doc="V4L2 device (prefer a stable /dev/v4l/by-id/... name)")
    fourcc: str = param("MJPG", choices=("MJPG", "YUYV"), doc="pixel format asked of the camera")
    gain: float = param(1.0, bounds=(0.0, 1000.0), doc="locked analogue gain, in the driver's V4L2 units")
    white_balance_K: float = param(4600.0, bounds=(2000.0, 10000.0), doc="locked white balance")
    lock_exposure: bool = param(True, doc="lock exposure, gain and white balance on connect (LED calibration)")


@dataclass(frozen=True)
class BenchFixedCameraConfig:
    """The Azure Kinect (see pbhw.drivers.azure_kinect); rate from ``[fixed_camera]``."""

    serial: str = param("", doc="device serial number; empty: the only connected device")
    helper_python: str = param(
        "", doc="interpreter with pyk4a-bundle and numpy<2 (pyk4a cannot import under NumPy 2); empty: this one"
    )
    playback: str = param("", doc="a K4A recording (.mkv) to replay instead of the device (dry runs)")
    color_resolution: str = param("720p", choices=("720p", "1080p", "1440p", "1536p", "2160p", "3072p"))
    depth_mode: str = param("NFOV_UNBINNED", choices=("NFOV_2X2BINNED", "NFOV_UNBINNED", "WFOV_2X2BINNED"))


@dataclass(frozen=True)
class BenchBoardConfig:
    """The sensor board link (see pbhw.drivers.sensor_board_serial / sensor_board_can)."""

    link: str = param("serial", choices=BOARD_LINKS, doc="serial port or CAN bus")
    port: str = param("/dev/ttyACM0", doc="serial: the port (prefer /dev/serial/by-id/...)")
    can_interface: str = param("socketcan", doc="CAN: python-can interface (socketcan, pcan, ...)")
    can_channel: str = param("can0", doc="CAN: channel of that interface")


@dataclass(frozen=True)
class BenchConfig:
    """What only a bench rig has: device addresses and the calibration folder."""

    arm: BenchArmConfig = param(BenchArmConfig())
    finger_camera: BenchFingerCameraConfig = param(BenchFingerCameraConfig())
    fixed_camera: BenchFixedCameraConfig = param(BenchFixedCameraConfig())
    board: BenchBoardConfig = param(BenchBoardConfig())
    calibration_dir: str = param("calibration/bench", doc="folder of <device>.json calibration files")


@dataclass(frozen=True)
class RigConfig:
    kind: str = param(choices=RIG_KINDS)
    task: str = param("open_cap", choices=TASKS)
    seed: int = param(0, bounds=(0, 2**63 - 1))
    start_cube_center_m: tuple[float, ...] = param((0.50, 0.0, 0.35), bounds=(-2.0, 2.0), length=3)
    start_cube_size_m: float = param(0.20, bounds=(0.0, 1.0), doc="edge of the start cube")
    arm: ArmConfig = param(ArmConfig())
    finger_camera: CameraConfig = param(CameraConfig())
    fixed_camera: CameraConfig = param(CameraConfig(rate_Hz=33.0, depth=True))
    board: BoardConfig = param(BoardConfig())
    safety: SafetyConfig = param(SafetyConfig())
    control: ControlConfig = param(ControlConfig())
    sensing: SensingConfig = param(SensingConfig())
    faults: tuple[FaultConfig, ...] = param(())
    bench: BenchConfig = param(BenchConfig(), doc="[bench] table: device addresses, bench rigs only")

    def __post_init__(self) -> None:
        if self.kind == "bench" and not self.bench.arm.robot_ip:
            raise ConfigError(
                "bench.arm.robot_ip", "missing: a bench rig needs the robot's FCI address; see pbhw/configs/bench.toml"
            )

    def replace(self, **changes: Any) -> RigConfig:
        """A copy with top-level fields changed, validated again."""
        new = dataclasses.replace(self, **changes)
        check(new)
        return new


def default_config_path(kind: str) -> Path:
    """Path of the shipped config of a rig kind."""
    return Path(str(resources.files("pbhw") / "configs" / f"{kind}.toml"))


def load_rig_config(path: str | Path) -> RigConfig:
    """Load and validate a rig config file."""
    return load_toml(RigConfig, path)


def rig_config_from_dict(data: dict[str, Any]) -> RigConfig:
    """Validate a rig config given as a mapping (as parsed from TOML)."""
    return from_dict(RigConfig, data)
