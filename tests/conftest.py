"""Shared fixtures."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from arm_bench import ArmBench, make_bench

from pbhw.control.kinematics import ArmKinematics
from pbhw.sim.scene import arm_xml_path


@pytest.fixture(scope="session")
def kinematics() -> ArmKinematics:
    return ArmKinematics(arm_xml_path())


@pytest.fixture
def bench(kinematics: ArmKinematics) -> Iterator[ArmBench]:
    b = make_bench(kinematics)
    yield b
    b.arm.close()
