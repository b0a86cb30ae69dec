"""The one exception root of pbhw and its specific errors.

Every error raised by pbhw code derives from :class:`PbhwError`, so a caller can catch the
whole family in one place. The arm errors carry libfranka's names where libfranka has one
(``controller_torque_discontinuity``, ``cartesian_reflex``, ...) in :attr:`ArmError.franka_error`.

Every pbhw error pickles, whatever its constructor takes: an error raised in a worker process
(``pbhw eval --workers N``) reaches the parent as itself, not as ``BrokenProcessPool``.
"""

from __future__ import annotations

from typing import Any


def _rebuild(cls: type[BaseException], args: tuple[Any, ...], state: dict[str, Any]) -> BaseException:
    """Unpickle a pbhw error without calling its ``__init__`` (whose signature is its own)."""
    exc = cls.__new__(cls, *args)
    exc.args = args
    exc.__dict__.update(state)
    return exc


class PbhwError(Exception):
    """Root of every pbhw error."""

    def __reduce__(self) -> tuple[Any, ...]:
        # Exception's own reduce calls cls(*self.args), which fails for every subclass whose
        # __init__ takes other arguments than its message (ConfigError, StaleDataError, ...).
        return (_rebuild, (type(self), self.args, dict(self.__dict__)))


class ConfigError(PbhwError, ValueError):
    """A configuration value is missing, unknown, of the wrong type or out of range.

    The message names the field (dotted path) and the valid range or options.
    """

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field


class InvalidArgumentError(PbhwError, ValueError):
    """A function was called with a value outside its contract (a shape, a range, a state):
    the message names the argument and what it takes. A ``ValueError``, as Python's own are."""


class DeviceError(PbhwError):
    """A device failed or refused an operation."""


class NotConnectedError(DeviceError):
    """An operation needs a connected device; call ``connect()`` (or use ``with``) first."""


class StaleDataError(DeviceError):
    """The newest sample is older than the consumer accepts."""

    def __init__(self, device: str, age_s: float, limit_s: float) -> None:
        super().__init__(f"{device}: newest sample is {age_s * 1e3:.1f} ms old (limit {limit_s * 1e3:.1f} ms)")
        self.device = device
        self.age_s = age_s
        self.limit_s = limit_s


class DeviceTimeoutError(DeviceError):
    """A device did not answer within its deadline."""


class DeviceDisconnectedError(DeviceError):
    """A device went away (cable pulled, board reset, process died)."""


class InvalidCommandError(PbhwError, ValueError):
    """A command has the wrong shape or non-finite values; it was not sent."""


class ArmError(DeviceError):
    """The arm stopped with an error; it holds position until ``recover()``.

    ``franka_error`` is libfranka's name for the same condition.
    """

    franka_error = "arm_error"


class TorqueDiscontinuityError(ArmError):
    """A commanded torque changed by more than the allowed rate (1 Nm per 1 ms tick)."""

    franka_error = "controller_torque_discontinuity"


class TorqueLimitError(ArmError):
    """A commanded torque exceeded the joint's torque limit."""

    franka_error = "tau_J_range_violation"


class JointLimitError(ArmError):
    """A joint left its position range."""

    franka_error = "joint_position_limits_violation"


class JointVelocityError(ArmError):
    """A joint exceeded its velocity limit."""

    franka_error = "joint_velocity_violation"


class ReflexError(ArmError):
    """External forces beyond the collision thresholds triggered the robot's reflex."""

    franka_error = "cartesian_reflex"


class CommunicationError(ArmError):
    """Too many control ticks passed without a new command (20 in a row on a Franka)."""

    franka_error = "communication_constraints_violation"


class SafetyStopError(PbhwError):
    """The safety layer latched a stop (e.g. contact force above its limit); see its cause."""


class CalibrationError(PbhwError, ValueError):
    """A calibration file is malformed, stale or belongs to another device."""
