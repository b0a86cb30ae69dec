"""Franka Emika Panda (FER) constants: datasheet limits and the names in the arm model.

Sources: Franka's "Robot and interface specifications" (joint, velocity and torque limits,
1 kHz torque control, 1 Nm/ms torque rate) and libfranka's defaults.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np

DOF = 7
CONTROL_PERIOD_S = 1e-3  # libfranka's real-time loop runs at 1 kHz.

Q_MIN_RAD = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
Q_MAX_RAD = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
DQ_MAX_RAD_S = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
TAU_MAX_NM = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
# |d tau / dt| < 1000 Nm/s: at most 1 Nm between two 1 ms ticks.
TAU_RATE_MAX_NM_PER_TICK = 1.0
# A lost command packet reuses the previous torque; this many in a row stop the robot.
MAX_MISSED_COMMANDS = 20

# Franka's "ready" pose (finger pointing down); the sim rig starts from a pose reached from it.
Q_READY_RAD = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])

# Names inside sim/assets/panda_finger.xml (MuJoCo sites become Pinocchio frames).
JOINT_NAMES = tuple(f"joint{i}" for i in range(1, DOF + 1))
ACTUATOR_NAMES = tuple(f"actuator{i}" for i in range(1, DOF + 1))
EE_SITE = "fingertip"
FLANGE_SITE = "flange"
FINGER_CAMERA = "finger_cam"
FINGER_LED = "finger_led"
FIXED_CAMERA = "fixed_cam"
ARM_BODIES = ("link1", "link2", "link3", "link4", "link5", "link6", "link7", "finger")


def arm_model_path() -> Path:
    """The arm's MJCF: the one model file both MuJoCo (the sim's scenes include it) and Pinocchio
    (:class:`pbhw.control.kinematics.ArmKinematics`, on the sim and on the bench) load. It ships
    with the sim's assets."""
    return Path(str(resources.files("pbhw.sim") / "assets" / "panda_finger.xml"))
