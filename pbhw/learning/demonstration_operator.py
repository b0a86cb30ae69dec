"""Who moves the arm while a demonstration is recorded (:func:`pbhw.learning.demonstrator.record_demonstration`):
what the recording loop hands an operator each control tick (:class:`Tick`), what it gets back
(:class:`OperatorCommand`), the :class:`Operator` protocol, and the bench's
:class:`FreeDriveOperator` (zero torque, the person guides the arm; skill boundaries marked, or
found afterwards by :func:`pbhw.learning.recorded_demonstration.segment_by_features`). The sim's
operator is :class:`pbhw.learning.scripted_operator.ScriptedOperator`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from pbhw.samples import FloatArray, RobotState
from pbhw.sensing.blending_state import BlendingState

NO_SKILL = -1


@dataclass
class Tick:
    """What the recording loop knows at one control tick (handed to the operator).

    Attributes:
        state: The arm's state.
        t_s: Time since the start of the demonstration [s].
        p_m, v_m_s: End-effector position [m] and linear velocity [m/s] (3,), base frame.
        features: The blending state from the sensing pipeline.
        success: Whether the reward sensor reports success (held).
        progress: The reward reading (see :func:`pbhw.tasks.reward_progress`).
    """

    state: RobotState
    t_s: float
    p_m: FloatArray
    v_m_s: FloatArray
    features: BlendingState
    success: bool
    progress: float


@dataclass
class OperatorCommand:
    """An operator's output for one tick.

    Attributes:
        a_des_m_s2: Desired end-effector acceleration (3,) [m/s²] for the OSC, or None for
            free-drive (zero commanded torque).
        skill: Index of the skill being demonstrated (into the task's skills), −1 for none.
        done: The demonstration is over.
    """

    a_des_m_s2: FloatArray | None
    skill: int
    done: bool = False


class Operator(Protocol):
    """Who moves the arm during a demonstration."""

    def command(self, tick: Tick) -> OperatorCommand:
        """The command for this tick."""
        ...


class FreeDriveOperator:
    """Bench: zero commanded torque (the robot compensates gravity), the person guides the arm.

    The person (a key, a pedal) calls :meth:`mark` at each skill boundary and :meth:`finish`
    at the end; without marks the recording is segmented from its features afterwards
    (:func:`segment_by_features`). ``max_duration_s`` ends the recording regardless.
    """

    def __init__(self, max_duration_s: float = 60.0) -> None:
        self.max_duration_s = max_duration_s
        self.skill = NO_SKILL
        self._done = False

    def mark(self, skill: int) -> None:
        """The person says: skill ``skill`` starts now (−1: no skill)."""
        self.skill = int(skill)

    def finish(self) -> None:
        """The person says: the demonstration is over."""
        self._done = True

    def command(self, tick: Tick) -> OperatorCommand:
        return OperatorCommand(None, self.skill, self._done or tick.t_s >= self.max_duration_s)
