"""The sensor board: a microcontroller that reads the task objects' reward sensors and
blinks the finger LED, reporting each LED edge with its own timestamp.

On the bench it is reached over serial or CAN (``pbhw.drivers``); in simulation a mock reads
the object joints. The board is one device; its two functions are exposed as
:class:`RewardSensors` and :class:`FingerLed` views that share its connection.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

from pbhw.interfaces.device import Device
from pbhw.samples import LedEdge, RewardSample


@dataclass(frozen=True, slots=True)
class LedPattern:
    """How the finger LED blinks.

    Attributes:
        period_s: Full on+off period in [s] for the fixed pattern.
        duty: Fraction of the period the LED is on, in (0, 1).
        pseudo_random: If True, each half period is lengthened or not by a pseudo-random
            bit sequence, which makes aligning edges with frames unambiguous.
        seed: Seed of the pseudo-random sequence.
    """

    period_s: float = 0.1
    duty: float = 0.5
    pseudo_random: bool = False
    seed: int = 1


@dataclass(frozen=True, slots=True)
class BoardInfo:
    """What the board says about itself in the handshake."""

    firmware_version: str
    protocol_version: int
    board_id: str


class RewardSensors(ABC):
    """Calibrated readings of the cap, dial and breaker sensors."""

    @abstractmethod
    def latest_reward(self) -> RewardSample | None:
        """The newest sample, or None before the first."""

    @abstractmethod
    def read_reward(self, max_age_s: float | None = None) -> RewardSample:
        """The newest sample; raises StaleDataError if older than ``max_age_s``
        (default: three sample periods)."""


class FingerLed(ABC):
    """The blinking LED beside the finger camera."""

    @abstractmethod
    def set_led_pattern(self, pattern: LedPattern | None) -> None:
        """Start blinking with ``pattern``; ``None`` switches the LED off."""

    @abstractmethod
    def led_edges(self) -> list[LedEdge]:
        """LED edges reported since the previous call, oldest first."""


class SensorBoard(Device, RewardSensors, FingerLed):
    """The microcontroller board carrying the reward sensors and the LED."""

    @abstractmethod
    def info(self) -> BoardInfo:
        """Identity and versions from the handshake."""

    @property
    @abstractmethod
    def sample_period_s(self) -> float:
        """Reward-sensor sample period in [s] (100 Hz by default)."""
