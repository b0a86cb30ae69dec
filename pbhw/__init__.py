"""pbhw: a sim-to-real hardware interface stack for contact-rich manipulation.

Quick start::

    import pbhw
    with pbhw.open_rig("sim", task="open_cap", seed=0) as rig:
        state = rig.arm.read_state()
"""

import os
from typing import TYPE_CHECKING, Any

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
from pbhw.render_threads import set_render_threads
from pbhw.samples import RobotState

# Mesa's software renderer: before this process's first GL context (see pbhw.render_threads).
set_render_threads(1)

if TYPE_CHECKING:
    from pbhw.rig import Rig, open_rig

__version__ = "0.1.0"


def __getattr__(name: str) -> Any:
    """``pbhw.Rig`` and ``pbhw.open_rig`` on first use: the rig imports Pinocchio, so that
    ``import pbhw`` (and ``pbhw --help``) stays light."""
    if name in ("Rig", "open_rig"):
        from pbhw import rig

        return getattr(rig, name)
    raise AttributeError(f"module 'pbhw' has no attribute {name!r}")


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
