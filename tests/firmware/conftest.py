"""Fixtures of the firmware-in-the-loop tests: the built ELFs and harnesses stopped after each test."""

from __future__ import annotations

import subprocess
from collections.abc import Iterator

import pytest
from pbsim_harness import FIRMWARE, FirmwareBuild, Harness, require_tools


@pytest.fixture(scope="session")
def firmware_build() -> FirmwareBuild:
    require_tools()
    out = subprocess.run(
        ["make", "-s", "-C", str(FIRMWARE), "firmware", "firmware-v2", "simavr"], capture_output=True, text=True
    )
    assert out.returncode == 0, out.stdout + out.stderr
    b = FIRMWARE / "build"
    return FirmwareBuild(b / "avr" / "sensor_board.elf", b / "avr" / "sensor_board_v2.elf", b / "simavr" / "pbsim")


@pytest.fixture
def harnesses() -> Iterator[list[Harness]]:
    """Harnesses started by a test, stopped after it whatever happens."""
    started: list[Harness] = []
    yield started
    for h in started:
        h.stop()
