"""The tasks: their names, skill chains and the success and reset rules on the reward sensor.

The one source of these rules: the evaluation protocol judges trials with :func:`is_success`
and :func:`is_reset`, the demonstrator and the training episodes read :func:`reward_progress`
against :data:`SUCCESS_THRESHOLD`, and the skill sets are ordered by :func:`task_skills`. The
scene's objects (``sim/scene.py``) are built so that these readings mean what they say.
"""

from __future__ import annotations

import math

from pbhw.errors import ConfigError
from pbhw.samples import RewardSample

TASKS = ("open_cap", "turn_dial", "turn_breaker")
"""The task names, in the paper's order."""

SKILL_CHAIN = ("reach", "adjust", "contact")
"""The skills every task starts with, in order."""

SOURCE_TASK = "open_cap"
"""The task whose skill chain and blending strategies the other tasks reuse (transfer, paper Fig. 3)."""

FINAL_SKILL = {"open_cap": "open_cap", "turn_dial": "turn_dial", "turn_breaker": "turn_breaker"}
"""The task-specific final skill of each task."""

SUCCESS_THRESHOLD = {"open_cap": math.radians(90.0), "turn_dial": math.radians(60.0), "turn_breaker": 0.5}
"""Success: :func:`reward_progress` above this (cap > 90 deg, dial > 60 deg, breaker on)."""

RESET_ANGLE_TOL_RAD = math.radians(10.0)
"""A cap or dial within this of zero [rad] is in its reset state."""


def check_task(task: str) -> str:
    """``task`` if it is one of :data:`TASKS`; else a :class:`ConfigError` naming the valid ones."""
    if task not in TASKS:
        raise ConfigError("task", f"unknown task {task!r}; valid: {', '.join(TASKS)}")
    return task


def task_skills(task: str) -> tuple[str, ...]:
    """The task's skills in order: reach, adjust, contact, its final skill."""
    return (*SKILL_CHAIN, FINAL_SKILL[check_task(task)])


def reward_progress(task: str, sample: RewardSample) -> float:
    """The reading the task is judged on: cap or dial angle [rad]; breaker 1.0 when on, else 0.0."""
    if check_task(task) == "open_cap":
        return float(sample.cap_angle_rad)
    if task == "turn_dial":
        return float(sample.dial_angle_rad)
    return 1.0 if sample.breaker_on else 0.0


def is_success(task: str, sample: RewardSample) -> bool:
    """The paper's success rule on one reward reading (cap > 90 deg, dial > 60 deg, breaker on)."""
    return reward_progress(task, sample) > SUCCESS_THRESHOLD[task]


def is_reset(task: str, sample: RewardSample) -> bool:
    """Whether the reading shows the object in its reset state (closed, at zero, off)."""
    if check_task(task) == "turn_breaker":
        return not sample.breaker_on
    return abs(reward_progress(task, sample)) < RESET_ANGLE_TOL_RAD
