"""Typed samples that devices return. Every sample carries two times:

* ``time``: the device's own timestamp in [s] (robot time, camera exposure time,
  microcontroller time), on the device's clock;
* ``host_time``: when the host received it, in [s] on the rig's :class:`~pbhw.clock.Clock`.

Arrays are NumPy, SI units (rad, rad/s, Nm, m, N), base frame "O" as in libfranka.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class RobotMode(StrEnum):
    """libfranka's robot modes that matter to a torque controller."""

    MOVE = "move"  # accepting torque commands
    REFLEX = "reflex"  # stopped by an error; holds until recover()
    IDLE = "idle"  # not under external control


@dataclass(frozen=True, slots=True)
class RobotState:
    """The arm's state at one control tick (the subset of libfranka's ``RobotState`` we use).

    Attributes:
        time: Robot time of this state in [s].
        host_time: Host receive time in [s].
        q: Measured joint positions in [rad], (7,).
        dq: Measured joint velocities in [rad/s], (7,).
        tau_J: Measured link-side joint torques in [Nm], (7,), including gravity.
        tau_J_d: The commanded torque of the previous tick as the robot applied it, in [Nm],
            (7,), excluding gravity.
        tau_ext_hat_filtered: Filtered estimate of the external joint torques in [Nm], (7,).
        O_T_EE: End-effector (fingertip) pose in the base frame, homogeneous (4, 4).
        robot_mode: Whether the arm accepts commands.
        last_error: libfranka's name of the error that stopped the arm, or "".
    """

    time: float
    host_time: float
    q: FloatArray
    dq: FloatArray
    tau_J: FloatArray
    tau_J_d: FloatArray
    tau_ext_hat_filtered: FloatArray
    O_T_EE: FloatArray
    robot_mode: RobotMode = RobotMode.MOVE
    last_error: str = ""


@dataclass(frozen=True, slots=True)
class CameraIntrinsics:
    """Pinhole intrinsics and distortion of one camera at one image size.

    Attributes:
        width_px, height_px: Image size in [px].
        K: Camera matrix (3, 3) in [px].
        dist: Distortion coefficients (OpenCV order k1, k2, p1, p2, k3), (5,).
    """

    width_px: int
    height_px: int
    K: FloatArray
    dist: FloatArray = field(default_factory=lambda: np.zeros(5))


@dataclass(frozen=True, slots=True)
class ImageSample:
    """One RGB frame.

    Attributes:
        time: Exposure (mid-exposure) time on the camera's clock in [s].
        host_time: Host receive time in [s].
        seq: Frame counter of the camera, increasing by one per frame produced; a gap means
            dropped frames.
        rgb: Colour image (H, W, 3) uint8.
        exposure_s: Exposure duration in [s].
    """

    time: float
    host_time: float
    seq: int
    rgb: NDArray[np.uint8]
    exposure_s: float


@dataclass(frozen=True, slots=True)
class RgbdSample:
    """One registered colour + depth frame (depth in the colour camera's geometry).

    Attributes:
        depth_m: Depth along the optical axis in [m] (H, W) float32; 0 where invalid.
    """

    time: float
    host_time: float
    seq: int
    rgb: NDArray[np.uint8]
    depth_m: NDArray[np.float32]
    exposure_s: float


@dataclass(frozen=True, slots=True)
class LedEdge:
    """One switch of the finger LED, reported by the sensor board.

    Attributes:
        time: Board time of the edge in [s].
        host_time: Host receive time in [s].
        on: True for a rising edge (LED switched on).
        seq: Edge counter of the board.
    """

    time: float
    host_time: float
    on: bool
    seq: int


@dataclass(frozen=True, slots=True)
class RewardSample:
    """The task objects' reward-sensor readings, calibrated.

    Attributes:
        time: Board time of the sample in [s].
        host_time: Host receive time in [s].
        seq: Sample counter of the board.
        cap_angle_rad: Flip-cap lid angle from the flex sensor, 0 = closed.
        dial_angle_rad: Dial angle from the potentiometer, 0 = reset position.
        breaker_volts: Breaker output voltage in [V].
        breaker_on: Breaker state after hysteresis and debounce.
    """

    time: float
    host_time: float
    seq: int
    cap_angle_rad: float
    dial_angle_rad: float
    breaker_volts: float
    breaker_on: bool


@dataclass(frozen=True, slots=True)
class Health:
    """A device's health summary.

    Attributes:
        connected: Whether the device is connected.
        ok: True when the device works normally.
        detail: Human-readable state.
        counters: Error and drop counters by name.
    """

    connected: bool
    ok: bool
    detail: str = ""
    counters: dict[str, int] = field(default_factory=dict)
