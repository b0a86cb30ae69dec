"""A movable target for the triangulation check: a small bright-green ball on a mocap body.

``pbhw calibrate triangulation`` moves it through the workspace (in sim the procedure plays
the operator who places it) and compares the sensing pipeline's triangulation of its image
centroid in both cameras with where it really is. The ball is visual only (no contacts), so
it never disturbs the arm or the task object, and green, a colour no task object has.
"""

from __future__ import annotations

import mujoco
import numpy as np

from pbhw.errors import ConfigError
from pbhw.samples import FloatArray
from pbhw.sim.scene import SceneExtra
from pbhw.sim.world import SimWorld

TARGET_BODY = "triangulation_target"
TARGET_RADIUS_M = 0.01
TARGET_RGBA = (0.1, 0.9, 0.1, 1.0)
PARKED_M = (0.0, 0.0, -0.5)
"""Where the target waits when not in use (under the table, out of every view)."""


def add_target(spec: mujoco.MjSpec) -> None:
    """Add the target ball (a mocap body, parked under the table) to ``spec``."""
    body = spec.worldbody.add_body(name=TARGET_BODY, mocap=True, pos=list(PARKED_M))
    body.add_geom(
        name=f"{TARGET_BODY}_ball",
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        size=[TARGET_RADIUS_M, 0.0, 0.0],
        rgba=list(TARGET_RGBA),
        contype=0,
        conaffinity=0,
        group=0,
    )


def target_scene_extra() -> SceneExtra:
    """The scene extra adding the target (for ``pbhw.sim.scene.scene_extras``)."""
    return add_target


def _mocap_id(world: SimWorld) -> int:
    bid = int(mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_BODY, TARGET_BODY))
    if bid < 0 or int(world.model.body_mocapid[bid]) < 0:
        raise ConfigError("calibration.target", "the scene has no triangulation target (built without it?)")
    return int(world.model.body_mocapid[bid])


def place_target(world: SimWorld, p_base_m: FloatArray) -> None:
    """Put the target's centre at ``p_base_m`` (3,), base frame, [m]."""
    world.data.mocap_pos[_mocap_id(world)] = np.asarray(p_base_m, dtype=float)


def target_position_m(world: SimWorld) -> FloatArray:
    """Ground truth: the target centre (3,) in the base frame, [m]."""
    return np.array(world.data.mocap_pos[_mocap_id(world)])
