"""pbhw: a sim-to-real hardware interface stack for contact-rich manipulation.

Quick start::

    import pbhw
    with pbhw.open_rig("sim", task="open_cap", seed=0) as rig:
        state = rig.arm.read_state()
"""

import os

# Offscreen rendering without a display or GPU (EGL on Mesa); must be set before MuJoCo is
# first imported. Set MUJOCO_GL yourself to use another backend.
os.environ.setdefault("MUJOCO_GL", "egl")

from pbhw.errors import (
    ArmError,
    CommunicationError,
    ConfigError,
    DeviceError,
    DeviceTimeoutError,
    InvalidCommandError,
    NotConnectedError,
    PbhwError,
    ReflexError,
    SafetyStopError,
    StaleDataError,
    TorqueDiscontinuityError,
)
from pbhw.rig import Rig, open_rig
from pbhw.samples import RobotState

__version__ = "0.1.0"

__all__ = [
    "ArmError",
    "CommunicationError",
    "ConfigError",
    "DeviceError",
    "DeviceTimeoutError",
    "InvalidCommandError",
    "NotConnectedError",
    "PbhwError",
    "ReflexError",
    "Rig",
    "RobotState",
    "SafetyStopError",
    "StaleDataError",
    "TorqueDiscontinuityError",
    "open_rig",
]
