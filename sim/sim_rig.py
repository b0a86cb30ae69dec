"""Build the sim rig: one SimWorld, a mock of every device on it.

``[board] transport`` picks the board: ``lockstep`` (default) is the sample-level mock stepped
with the world (:mod:`pbhw.sim.mock_board`, bit-reproducible); ``wire`` is the real serial
driver on a pty to the wire-level mock (:mod:`pbhw.sim.wire_board_rig`; not bit-reproducible).
"""

from __future__ import annotations

from pbhw.control.kinematics import ArmKinematics
from pbhw.errors import ConfigError
from pbhw.interfaces import Device, SensorBoard
from pbhw.rig import Rig
from pbhw.rig_config import RigConfig
from pbhw.sim.ground_truth_calibration import METHOD as GROUND_TRUTH_METHOD
from pbhw.sim.ground_truth_calibration import write_ground_truth_calibrations
from pbhw.sim.mock_arm import ARM_FAULT_KINDS, MockArm
from pbhw.sim.mock_board import BOARD_FAULT_KINDS, MockSensorBoard
from pbhw.sim.mock_camera import CAMERA_FAULT_KINDS, MockRgbCamera, MockRgbdCamera
from pbhw.sim.scene import arm_xml_path
from pbhw.sim.wire_board_rig import WIRE_FAULT_KINDS, build_wire_board, check_board_faults
from pbhw.sim.world import SimWorld


def fault_kinds(config: RigConfig) -> dict[str, tuple[str, ...]]:
    """The fault kinds each mock device of this rig accepts."""
    board = WIRE_FAULT_KINDS if config.board.transport == "wire" else BOARD_FAULT_KINDS
    return {
        "arm": ARM_FAULT_KINDS,
        "finger_camera": CAMERA_FAULT_KINDS,
        "fixed_camera": CAMERA_FAULT_KINDS,
        "board": board,
    }


def check_sim_config(config: RigConfig) -> None:
    """What :func:`build_sim_rig` refuses, without building: a fault of a kind its device does
    not have (e.g. ``reflex`` on a camera, ``board_reset`` on the lockstep board)."""
    check_board_faults(config)
    kinds = fault_kinds(config)
    for i, f in enumerate(config.faults):
        if f.kind not in kinds[f.device]:
            raise ConfigError(
                f"faults[{i}].kind", f"{f.kind!r} does not apply to {f.device}; valid kinds: {list(kinds[f.device])}"
            )


def build_sim_rig(config: RigConfig) -> Rig:
    """The MuJoCo rig of ``config.task``, deterministic for ``config.seed`` (with the lockstep
    board)."""
    check_sim_config(config)
    world = SimWorld(config)
    faults = config.faults
    board: SensorBoard
    backends: tuple[Device, ...] = ()
    if config.board.transport == "wire":
        board, backend = build_wire_board(world, config)
        backends = (backend,)
    else:
        board = MockSensorBoard(world, config.board)
    return Rig(
        config=config,
        clock=world.clock,
        kinematics=ArmKinematics(arm_xml_path(), task_damping=config.control.damping_lambda),
        arm=MockArm(world, config.arm, faults),
        finger_camera=MockRgbCamera(world, config.finger_camera, "finger_cam", "finger_camera"),
        fixed_camera=MockRgbdCamera(world, config.fixed_camera, "fixed_cam", "fixed_camera"),
        board=board,
        world=world,
        backends=backends,
        truth_calibrations=lambda directory: (
            write_ground_truth_calibrations(directory, world.model, config),
            GROUND_TRUTH_METHOD,
        ),
    )
