"""The one MuJoCo world behind every mock: one MjModel, one MjData, one clock.

Every mock device holds the same :class:`SimWorld`. The arm mock advances it by one control
tick per ``read_state()``; after each tick the world runs the per-tick hooks that the other
mocks registered (cameras capture when a frame is due, the sensor board samples), so all
devices stay in lockstep on the simulation clock. Random streams are derived from the rig
seed, one per consumer, so the same seed gives the same trial bit for bit.
"""

from __future__ import annotations

from collections.abc import Callable

import mujoco
import numpy as np

from pbhw.clock import SimClock
from pbhw.errors import ConfigError, InvalidArgumentError
from pbhw.franka_constants import ACTUATOR_NAMES, ARM_BODIES, DOF, EE_SITE, JOINT_NAMES, Q_READY_RAD
from pbhw.rig_config import RigConfig
from pbhw.samples import FloatArray
from pbhw.sim.scene import TaskObject, build_scene, task_object

TickHook = Callable[[], None]

# Stream names for the per-consumer random generators (order fixes the streams per seed).
_STREAMS = ("arm", "finger_camera", "fixed_camera", "board", "faults", "start")


class SimWorld:
    """The simulated world of one task scene."""

    def __init__(self, config: RigConfig) -> None:
        self.config = config
        self.task: TaskObject = task_object(config.task)
        self.model: mujoco.MjModel = build_scene(config.task)
        self.data = mujoco.MjData(self.model)
        period = config.arm.control_period_s
        substeps = period / self.model.opt.timestep
        if abs(substeps - round(substeps)) > 1e-9 or round(substeps) < 1:
            raise ConfigError(
                "arm.control_period_s",
                f"{period} s must be a whole multiple of the physics step {self.model.opt.timestep} s",
            )
        self.substeps = round(substeps)
        self.clock = SimClock(period)
        self._hooks: list[TickHook] = []
        seeds = np.random.SeedSequence(config.seed).spawn(len(_STREAMS))
        self.rngs = {name: np.random.default_rng(s) for name, s in zip(_STREAMS, seeds, strict=True)}

        m = self.model
        self.arm_qpos_adr = np.array([m.jnt_qposadr[m.joint(n).id] for n in JOINT_NAMES])
        self.arm_dof_adr = np.array([m.jnt_dofadr[m.joint(n).id] for n in JOINT_NAMES])
        self.arm_actuator_ids = np.array([m.actuator(n).id for n in ACTUATOR_NAMES])
        first = int(self.arm_actuator_ids[0])
        if not np.array_equal(self.arm_actuator_ids, np.arange(first, first + DOF)):
            raise ConfigError("scene", f"the arm's actuators must be contiguous, got ids {self.arm_actuator_ids}")
        # A slice into data.ctrl (cheaper than fancy indexing at 1 kHz).
        self.arm_ctrl = slice(first, first + DOF)
        self.arm_body_ids = frozenset(m.body(n).id for n in ARM_BODIES)
        self.ee_site_id = m.site(EE_SITE).id
        joint = m.joint(self.task.joint)
        self.object_qpos_adr = int(m.jnt_qposadr[joint.id])
        self.object_dof_adr = int(m.jnt_dofadr[joint.id])
        self.object_range_rad = (float(m.jnt_range[joint.id][0]), float(m.jnt_range[joint.id][1]))
        self.reset(Q_READY_RAD)

    # -- lockstep --------------------------------------------------------------------------
    def add_tick_hook(self, hook: TickHook) -> None:
        """Run ``hook()`` after every control tick (cameras, sensor board)."""
        self._hooks.append(hook)

    def remove_tick_hook(self, hook: TickHook) -> None:
        if hook in self._hooks:
            self._hooks.remove(hook)

    def step(self) -> None:
        """Advance physics by one control tick and run the tick hooks."""
        for _ in range(self.substeps):
            mujoco.mj_step(self.model, self.data)
        self.clock.advance()
        for hook in self._hooks:
            hook()

    @property
    def time_s(self) -> float:
        return self.clock.now()

    # -- state -----------------------------------------------------------------------------
    def reset(self, q_arm: FloatArray, object_angle_rad: float | None = None) -> None:
        """Put the arm at rest at ``q_arm`` and the task object at ``object_angle_rad``
        (default: the task's reset state, e.g. the breaker off).

        The clock keeps running (a reset is an event inside a run, not a new run).
        """
        q_arm = np.asarray(q_arm, dtype=float)
        if q_arm.shape != (DOF,) or not np.all(np.isfinite(q_arm)):
            raise InvalidArgumentError(f"q_arm must be 7 finite joint positions, got {q_arm!r}")
        d = self.data
        d.qvel[:] = 0.0
        d.qacc[:] = 0.0
        d.qacc_warmstart[:] = 0.0
        d.ctrl[:] = 0.0
        d.qfrc_applied[:] = 0.0
        d.qpos[self.arm_qpos_adr] = q_arm
        d.qpos[self.object_qpos_adr] = self.task.reset_angle_rad if object_angle_rad is None else object_angle_rad
        mujoco.mj_forward(self.model, d)

    def object_angle_rad(self) -> float:
        """Ground-truth angle of the task object's joint (for the reward-sensor mock)."""
        return float(self.data.qpos[self.object_qpos_adr])

    def ee_position_m(self) -> FloatArray:
        return np.array(self.data.site_xpos[self.ee_site_id])
