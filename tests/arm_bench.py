"""Test helpers: a sim world with the mock arm, without cameras (fast)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from pbhw.control.kinematics import ArmKinematics
from pbhw.control.workspace import R_O_EE_DOWN
from pbhw.rig import resolve_config
from pbhw.rig_config import RigConfig, rig_config_from_dict
from pbhw.sim.mock_arm import MockArm
from pbhw.sim.world import SimWorld


@dataclass
class ArmBench:
    config: RigConfig
    world: SimWorld
    arm: MockArm
    kin: ArmKinematics

    def place(self, p_m: np.ndarray) -> None:
        """Teleport the arm at rest so the fingertip is at ``p_m``, finger down."""
        from pbhw.franka_constants import Q_READY_RAD

        q = self.kin.inverse_kinematics(np.asarray(p_m, dtype=float), R_O_EE_DOWN, Q_READY_RAD, q_posture=Q_READY_RAD)
        self.world.reset(q)


def make_bench(kinematics: ArmKinematics, **overrides: Any) -> ArmBench:
    """A world + connected mock arm; ``overrides`` are top-level config entries (tables as dicts)."""
    base = resolve_config("sim")
    if overrides:
        cfg_dict = _to_dict(base)
        for key, value in overrides.items():
            if isinstance(value, dict) and isinstance(cfg_dict.get(key), dict):
                cfg_dict[key] = {**cfg_dict[key], **value}
            else:
                cfg_dict[key] = value
        config = rig_config_from_dict(cfg_dict)
    else:
        config = base
    world = SimWorld(config)
    arm = MockArm(world, config.arm, config.faults)
    arm.connect()
    return ArmBench(config, world, arm, kinematics)


def _to_dict(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [_to_dict(v) for v in obj]
    return obj


