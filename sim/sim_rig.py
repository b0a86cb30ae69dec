"""Build the sim rig: one SimWorld, a mock of every device on it."""

from __future__ import annotations

from pbhw.kinematics import ArmKinematics
from pbhw.rig import Rig
from pbhw.rig_config import RigConfig
from pbhw.sim.mock_arm import MockArm
from pbhw.sim.mock_board import MockSensorBoard
from pbhw.sim.mock_camera import MockRgbCamera, MockRgbdCamera
from pbhw.sim.scene import arm_xml_path
from pbhw.sim.world import SimWorld


def build_sim_rig(config: RigConfig) -> Rig:
    """The MuJoCo rig of ``config.task``, deterministic for ``config.seed``."""
    world = SimWorld(config)
    faults = config.faults
    return Rig(
        config=config,
        clock=world.clock,
        kinematics=ArmKinematics(arm_xml_path(), task_damping=config.control.damping_lambda),
        arm=MockArm(world, config.arm, faults),
        finger_camera=MockRgbCamera(world, config.finger_camera, "finger_cam", "finger_camera"),
        fixed_camera=MockRgbdCamera(world, config.fixed_camera, "fixed_cam", "fixed_camera"),
        board=MockSensorBoard(world, config.board),
        world=world,
    )
