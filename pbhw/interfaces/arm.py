"""The torque-controlled arm, with libfranka's torque contract.

Contract (what the real Franka enforces and the mock enforces too):

* one command per 1 ms tick: ``read_state()`` returns the state of the current tick (in
  simulation it first advances the world by one tick), then ``write_torque(tau)`` sets the
  torque for the next tick;
* the commanded torque excludes gravity: the robot adds it;
* ``tau_J_d`` in the next state echoes the command as applied;
* a change above 1 Nm per tick in any joint raises
  :class:`~pbhw.errors.TorqueDiscontinuityError`; a torque beyond the joint's limit raises
  :class:`~pbhw.errors.TorqueLimitError`; a NaN, Inf or wrong-length command raises
  :class:`~pbhw.errors.InvalidCommandError` and is never applied;
* a tick without a command reuses the previous one; 20 in a row stop the arm;
* contact beyond the collision thresholds is a reflex: the arm stops and holds, every
  ``write_torque`` raises :class:`~pbhw.errors.ReflexError` until ``recover()``.

Commands should go through :class:`pbhw.control.safety.SafetyLayer`, which keeps them inside this
contract.
"""

from __future__ import annotations

from abc import abstractmethod

import numpy as np
from numpy.typing import ArrayLike

from pbhw.errors import InvalidCommandError
from pbhw.franka_constants import DOF
from pbhw.interfaces.device import Device
from pbhw.samples import FloatArray, RobotState


def validate_torque(tau_Nm: ArrayLike) -> FloatArray:
    """The command as a (7,) float64 array [Nm]; InvalidCommandError (naming what is wrong) for
    a wrong shape, anything but real numbers (floats or integers; strings, bools, complex
    numbers and objects are refused rather than converted) or NaN/Inf. The one check of the
    mock and the real arm and the safety layer: a rejected command is never sent."""
    if isinstance(tau_Nm, np.ndarray):
        kind = tau_Nm.dtype.kind
    else:
        try:
            kind = np.asarray(tau_Nm).dtype.kind
        except (TypeError, ValueError) as exc:
            raise InvalidCommandError(f"torque command is not an array of real numbers: {exc}; not sent") from exc
        if kind in "fiu" and isinstance(tau_Nm, list | tuple) and any(isinstance(x, bool | np.bool_) for x in tau_Nm):
            kind = "b"  # NumPy converts a bool among numbers silently
    if kind not in "fiu":
        raise InvalidCommandError(
            f"torque command must be real numbers (float or integer), got {np.asarray(tau_Nm).dtype} values; not sent"
        )
    tau = np.asarray(tau_Nm, dtype=np.float64)
    if tau.shape != (DOF,):
        raise InvalidCommandError(f"torque command must have shape ({DOF},), got {tau.shape}; not sent")
    if not np.isfinite(tau).all():
        bad = [int(i) + 1 for i in np.flatnonzero(~np.isfinite(tau))]
        raise InvalidCommandError(f"torque command has NaN/Inf at joints {bad}; not sent")
    return tau


class Arm(Device):
    """A 7-DoF torque-controlled arm."""

    dof: int = 7

    @property
    @abstractmethod
    def control_period_s(self) -> float:
        """Period of the torque loop in [s] (1 ms on a Franka)."""

    @abstractmethod
    def read_state(self) -> RobotState:
        """State of the current control tick (in simulation, advances the world one tick)."""

    @abstractmethod
    def write_torque(self, tau_Nm: ArrayLike) -> None:
        """Command joint torques in [Nm], (7,), excluding gravity, for the next tick."""

    @abstractmethod
    def recover(self) -> None:
        """Clear an error or reflex (libfranka's automatic error recovery).

        After recovery the previous command is zero: the next command must start near zero.
        """

    @property
    @abstractmethod
    def collision_thresholds(self) -> tuple[np.ndarray, float]:
        """(per-joint external torque threshold in [Nm] (7,), Cartesian force threshold in [N])."""
