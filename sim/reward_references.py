"""The sim's operator for the reward calibration: each task object's joint held at reference
angles, measured through the wire-level board mock and the serial driver.

:func:`sim_reward_session` opens, for one sensor, the task scene whose object carries it
(``cap`` -> ``open_cap``, ``dial`` -> ``turn_dial``, ``breaker`` -> ``turn_breaker``), a
:class:`~pbhw.sim.board_wire_mock.WireBoardMock` reading that object's joint, and a
:class:`~pbhw.drivers.sensor_board_serial.SerialSensorBoard` on the mock's pty: the raw counts
reach the calibration through the same session code as on the bench.
:class:`SimJointReference` holds the joint kinematically (``qpos``, no physics step), so the
angle the sensor model sees is exactly the reference: the ground truth of the sim check.
"""

from __future__ import annotations

import contextlib
import math
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import mujoco
import numpy as np

from pbhw.calibration.reward_readings import BoardCounts
from pbhw.drivers.board_calibration import RewardCalibration
from pbhw.drivers.sensor_board_serial import SerialSensorBoard
from pbhw.errors import CalibrationError
from pbhw.rig import resolve_config
from pbhw.sim.board_wire_mock import WireBoardMock
from pbhw.sim.world import SimWorld

TASK_OF_SENSOR = {"cap": "open_cap", "dial": "turn_dial", "breaker": "turn_breaker"}
"""The task scene whose object carries each reward sensor."""
SAMPLE_RATE_HZ = 200
"""Raw sample rate asked of the board during calibration (its maximum) [Hz]."""


class SimJointReference:
    """Holds one sim world's task-object joint at the reference angles.

    Args:
        world: The world whose task object carries the sensor.
        sensor: The sensor on that object (``cap``, ``dial``, ``breaker``).
    """

    def __init__(self, world: SimWorld, sensor: str) -> None:
        self.world = world
        self.sensor = sensor

    def hold(self, sensor: str, angle_rad: float) -> None:
        if sensor != self.sensor:
            raise CalibrationError(f"this scene ({self.world.config.task}) carries the {self.sensor}, not the {sensor}")
        lo, hi = self.world.object_range_rad
        if not lo - 1e-9 <= angle_rad <= hi + 1e-9:
            raise CalibrationError(
                f"{sensor}: reference {math.degrees(angle_rad):.1f} deg is outside the joint range "
                f"[{math.degrees(lo):.1f}, {math.degrees(hi):.1f}] deg"
            )
        w = self.world
        w.data.qpos[w.object_qpos_adr] = angle_rad
        w.data.qvel[w.object_dof_adr] = 0.0
        mujoco.mj_kinematics(w.model, w.data)


def _codec() -> str:
    return "c" if shutil.which("gcc") and shutil.which("make") else "python"


@contextlib.contextmanager
def sim_reward_session(
    sensor: str, seed: int = 0, calibration: RewardCalibration | None = None
) -> Iterator[tuple[BoardCounts, SimJointReference, SerialSensorBoard]]:
    """The counts source, the reference setter and the board link for ``sensor`` in sim (module
    doc); everything is closed on exit. ``calibration`` is the one the board link applies to its
    calibrated readings (default: the sim's sensor models)."""
    if sensor not in TASK_OF_SENSOR:
        raise CalibrationError(f"unknown reward sensor {sensor!r}; valid: {sorted(TASK_OF_SENSOR)}")
    world = SimWorld(resolve_config("sim", task=TASK_OF_SENSOR[sensor], seed=seed))
    with tempfile.TemporaryDirectory(prefix="pbhw-board-") as tmp:
        mock = WireBoardMock.from_world(world, link=Path(tmp) / "board.pty", seed=seed, codec=_codec()).start()
        try:
            board = SerialSensorBoard(mock.port, calibration, sample_rate_Hz=SAMPLE_RATE_HZ)
            board.connect()
            try:
                yield BoardCounts(board), SimJointReference(world, sensor), board
            finally:
                board.close()
        finally:
            mock.stop()


def check_recovered_angles(
    calibration: RewardCalibration, n_angles: int = 15, seed: int = 0, samples: int = 4
) -> dict[str, list[tuple[float, float]]]:
    """Ground-truth check of a reward calibration: each angle sensor's joint held at both ends
    of its range and ``n_angles - 2`` random angles in between (none of them a reference,
    almost surely), its raw counts read back through the board link and converted by
    ``calibration`` (the conversion the drivers apply); returns, by sensor, (sim joint angle,
    calibrated reading) pairs [rad] (the reading is the median of ``samples``)."""
    rng = np.random.default_rng(seed)
    out: dict[str, list[tuple[float, float]]] = {}
    for sensor, poly, channel in (("cap", calibration.cap, 0), ("dial", calibration.dial, 1)):
        pairs = []
        with sim_reward_session(sensor, seed, calibration) as (source, setter, _board):
            lo, hi = setter.world.object_range_rad
            for angle in (lo, hi, *rng.uniform(lo, hi, max(0, n_angles - 2))):
                setter.hold(sensor, float(angle))
                counts = source.read_counts(samples)[:, channel]
                pairs.append((setter.world.object_angle_rad(), float(np.median([poly(float(c)) for c in counts]))))
        out[sensor] = pairs
    return out
