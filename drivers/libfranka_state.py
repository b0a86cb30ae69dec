"""libfranka's robot state in pbhw's terms: column-major transforms to (4, 4) matrices,
``RobotMode`` to :class:`~pbhw.samples.RobotMode`, a state to a :class:`~pbhw.samples.RobotState`
(SI units, ``time`` [s]), and snapshots of a state that outlive a control callback.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from pbhw.drivers.libfranka_errors import franka_error_names
from pbhw.errors import DeviceError
from pbhw.franka_constants import DOF
from pbhw.samples import FloatArray, RobotMode, RobotState


def matrix_from_column_major(values: ArrayLike) -> FloatArray:
    """libfranka's 16-value column-major homogeneous transform as a (4, 4) matrix."""
    a = np.asarray(values, dtype=float)
    if a.shape != (16,):
        raise DeviceError(f"expected a 16-value column-major transform from libfranka, got shape {a.shape}")
    return a.reshape(4, 4, order="F")


def column_major_from_matrix(T: ArrayLike) -> list[float]:
    """A (4, 4) homogeneous transform as libfranka's 16 column-major values."""
    return [float(x) for x in np.asarray(T, dtype=float).reshape(4, 4).flatten(order="F")]


def _vector(state: Any, field: str) -> FloatArray:
    v = np.array(getattr(state, field), dtype=float)
    if v.shape != (DOF,):
        raise DeviceError(f"libfranka state field {field} has shape {v.shape}, expected ({DOF},)")
    return v


def to_seconds(value: Any) -> float:
    """A libfranka Duration (``to_sec()``) or a plain number, in [s]."""
    return float(value.to_sec()) if hasattr(value, "to_sec") else float(value)


def robot_mode_of(raw_mode: Any) -> RobotMode:
    """pbhw's mode for libfranka's ``RobotMode`` (Move, Reflex, Idle, Guiding, UserStopped,
    AutomaticErrorRecovery, Other)."""
    name = str(getattr(raw_mode, "name", raw_mode)).rsplit(".", 1)[-1].lower()
    if name == "move":
        return RobotMode.MOVE
    if name == "reflex":
        return RobotMode.REFLEX
    return RobotMode.IDLE


def robot_state_from_libfranka(raw: Any, host_time: float, error: str = "") -> RobotState:
    """A :class:`RobotState` from libfranka's ``RobotState`` (either binding, or a snapshot
    with the same attribute names): column-major ``O_T_EE`` to (4, 4), ``time`` (a Duration)
    to [s]; ``error`` (pbhw's stopped state) overrides the mode and the error name."""
    current = franka_error_names(raw.current_errors) or franka_error_names(getattr(raw, "last_motion_errors", ""))
    mode = robot_mode_of(raw.robot_mode)
    if error:
        mode = RobotMode.REFLEX
    return RobotState(
        time=to_seconds(raw.time),
        host_time=host_time,
        q=_vector(raw, "q"),
        dq=_vector(raw, "dq"),
        tau_J=_vector(raw, "tau_J"),
        tau_J_d=_vector(raw, "tau_J_d"),
        tau_ext_hat_filtered=_vector(raw, "tau_ext_hat_filtered"),
        O_T_EE=matrix_from_column_major(raw.O_T_EE),
        robot_mode=mode,
        last_error=error or (current[0] if current else ""),
    )


_SNAPSHOT_FIELDS = (
    "time",
    "q",
    "dq",
    "tau_J",
    "tau_J_d",
    "tau_ext_hat_filtered",
    "O_T_EE",
    "F_T_NE",
    "F_T_EE",
    "robot_mode",
)


def state_snapshot(state: Any) -> SimpleNamespace:
    """A copy of the fields the driver reads (a callback's state may not outlive the call)."""
    snap = SimpleNamespace(**{f: getattr(state, f) for f in _SNAPSHOT_FIELDS if hasattr(state, f)})
    snap.time = to_seconds(state.time)
    snap.current_errors = ",".join(franka_error_names(state.current_errors))
    snap.last_motion_errors = ",".join(franka_error_names(getattr(state, "last_motion_errors", "")))
    return snap
