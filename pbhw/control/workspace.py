"""Start positions and the end-effector orientation the tasks use.

Every trial starts with the fingertip at a position drawn uniformly from a cube (20 cm on the
paper's protocol), the finger pointing down (R_O_EE = diag(1, -1, -1), as in Franka's ready
pose with the finger mount's -45 deg), which the controller then holds.
"""

from __future__ import annotations

import numpy as np

from pbhw.control.kinematics import ArmKinematics
from pbhw.franka_constants import Q_READY_RAD
from pbhw.rig_config import RigConfig
from pbhw.samples import FloatArray

# The held end-effector orientation: x along base x, finger (z) pointing down.
R_O_EE_DOWN = np.diag([1.0, -1.0, -1.0])


def sample_in_cube(center_m: FloatArray, size_m: float, rng: np.random.Generator, n: int = 1) -> FloatArray:
    """``n`` positions (n, 3) uniform in the axis-aligned cube of edge ``size_m``."""
    center = np.asarray(center_m, dtype=float)
    return center + rng.uniform(-size_m / 2.0, size_m / 2.0, size=(n, 3))


def start_configuration(
    config: RigConfig, kinematics: ArmKinematics, rng: np.random.Generator
) -> tuple[FloatArray, FloatArray]:
    """A seeded start: (fingertip position (3,) in the start cube, joint positions (7,))."""
    p = sample_in_cube(np.array(config.start_cube_center_m), config.start_cube_size_m, rng)[0]
    q = kinematics.inverse_kinematics(p, R_O_EE_DOWN, Q_READY_RAD, q_posture=Q_READY_RAD)
    return p, q
