"""The wire-level board mock (pbhw.sim.board_wire_mock) served over a pty to SerialSensorBoard:
physical sensor models through the firmware's protocol code, reconnection after a cable pull
and a board reset."""

from __future__ import annotations

import itertools
import shutil
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from pbhw.drivers.sensor_board_serial import SerialSensorBoard
from pbhw.errors import StaleDataError
from pbhw.interfaces import LedPattern
from pbhw.sim.board_wire_mock import WireBoardMock

CODEC = "c" if shutil.which("gcc") and shutil.which("make") else "python"


def wait_until(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


class Angle:
    def __init__(self, v: float) -> None:
        self.v = v

    def __call__(self) -> float:
        return self.v


@pytest.fixture
def rig(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[tuple[WireBoardMock, SerialSensorBoard, Angle]]:
    sensor = getattr(request, "param", "cap")
    angle = Angle(0.8)
    mock = WireBoardMock(angle, sensor, link=tmp_path / "board.pty", codec=CODEC).start()
    board = SerialSensorBoard(mock.port, led_pattern=LedPattern(period_s=0.04))
    board.connect()
    try:
        yield mock, board, angle
    finally:
        board.close()
        mock.stop()


@pytest.mark.parametrize("rig", ["cap", "dial"], indirect=True)
def test_angles_through_the_sensor_models(rig: tuple[WireBoardMock, SerialSensorBoard, Angle]) -> None:
    mock, board, angle = rig
    field = "cap_angle_rad" if mock.sensor == "cap" else "dial_angle_rad"
    for a in (0.8, 0.1, 2.4):
        angle.v = a
        n = board.health().counters["samples"]
        wait_until(lambda n=n: board.health().counters["samples"] >= n + 5, 3, "samples")  # type: ignore[misc]
        s = board.read_reward()
        assert getattr(s, field) == pytest.approx(a, abs=5e-3)  # 1 LSB ≈ 1.3-4 mrad, fit < 0.4 mrad
    c = board.health().counters
    assert c["crc_errors"] == c["lost_frames"] == c["samples_lost"] == 0, c
    assert len(board.led_edges()) >= 4 and board.info().board_id == "PBSBWIRE"


@pytest.mark.parametrize("rig", ["breaker"], indirect=True)
def test_breaker_bounce_does_not_chatter(rig: tuple[WireBoardMock, SerialSensorBoard, Angle]) -> None:
    mock, board, angle = rig
    mock.bounce_s = 0.04  # chatter over four sample periods
    for a in (-0.2, 0.2, -0.2):
        angle.v = a
        time.sleep(0.3)
    samples = board.drain_rewards()
    states = [s.breaker_on for s in samples]
    flips = sum(1 for x, y in itertools.pairwise(states) if x != y)
    assert flips == 2, states  # on once, off once


def test_cable_pull_and_board_reset(rig: tuple[WireBoardMock, SerialSensorBoard, Angle]) -> None:
    mock, board, _ = rig
    wait_until(lambda: board.health().ok and board.health().counters["samples"] > 10, 3, "samples")
    mock.pull_cable(0.4)
    wait_until(lambda: not board.session_up, 3, "the pull to be noticed")
    with pytest.raises(StaleDataError):
        board.read_reward()
    wait_until(lambda: board.session_up and board.health().ok, 5, "reconnection")
    assert board.health().counters["board_resets"] == 0
    mock.reset_board()
    wait_until(lambda: board.health().counters["board_resets"] == 1, 3, "the reset to be noticed")
    wait_until(lambda: board.session_up and board.health().ok, 5, "a new session")
    board.read_reward()
    c = board.health().counters
    assert c["sessions"] == 3 and c["samples_lost"] >= 20, c
