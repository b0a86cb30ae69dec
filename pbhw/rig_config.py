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

TASKS = ("open_cap", "turn_dial", "turn_breaker")
RIG_KINDS = ("sim", "bench")
FAULT_DEVICES = ("arm", "finger_camera", "fixed_camera", "board")
FAULT_KINDS = ("drop", "late", "freeze", "disconnect", "reflex", "board_reset", "cable_pull")
BOARD_TRANSPORTS = ("lockstep", "wire")
"""How the sim rig serves ``rig.board``: ``lockstep`` (the sample-level mock, stepped with the
world, bit-reproducible) or ``wire`` (the real serial driver on a pty to the wire-level mock,
which runs in its own thread on the host clock: not reproducible; see pbhw.sim.wire_board_rig)."""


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
    """Operational-space control gains (see pbhw.osc)."""

    orientation_kp_per_s2: float = param(400.0, bounds=(0.0, 1e4), doc="orientation stiffness")
    orientation_kd_per_s: float = param(40.0, bounds=(0.0, 1e3))
    nullspace_kp_per_s2: float = param(25.0, bounds=(0.0, 1e3), doc="posture stiffness")
    nullspace_kd_per_s: float = param(10.0, bounds=(0.0, 1e3))
    damping_lambda: float = param(1e-3, bounds=(0.0, 1.0), doc="damping of the operational-space inertia inverse")
    max_accel_m_s2: float = param(20.0, bounds=(0.1, 200.0), doc="clip of the commanded accel")
    reach_kp_per_s2: float = param(400.0, bounds=(1.0, 1e4), doc="demo target stiffness")
    reach_kd_per_s: float = param(40.0, bounds=(0.1, 1e3))
    force_filter_cutoff_Hz: float = param(20.0, bounds=(0.1, 500.0), doc="f_c low-pass")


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
    cable_pull (the pty and its link vanish for ``duration_s``, then a new one appears).
    """

    device: str = param(choices=FAULT_DEVICES)
    kind: str = param(choices=FAULT_KINDS)
    start_s: float = param(0.0, bounds=(0.0, 1e6))
    duration_s: float = param(1e9, bounds=(0.0, 1e9))
    probability: float = param(1.0, bounds=(0.0, 1.0))
    delay_s: float = param(0.0, bounds=(0.0, 10.0))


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
