"""One clock for every sample.

Each sample carries the device's own timestamp and the host's receive time taken from a
:class:`Clock`. On the bench the clock is the host's monotonic clock; in simulation it is the
simulation time, advanced by the world's lockstep scheduler, so that the same seed gives the
same trial bit for bit.
"""

from __future__ import annotations

import time
from typing import Protocol

from pbhw.errors import InvalidArgumentError


class Clock(Protocol):
    """A monotonic time source in seconds."""

    def now(self) -> float:
        """Current time in [s]; never decreases."""
        ...


class MonotonicClock:
    """The host's monotonic clock (``time.monotonic``), for real devices."""

    def now(self) -> float:
        return time.monotonic()


class SimClock:
    """Simulation time: advanced only by the simulation, in whole control ticks.

    Time is kept as an integer tick count so that repeated advances never accumulate
    floating-point drift.
    """

    def __init__(self, tick_s: float) -> None:
        if not tick_s > 0.0:
            raise InvalidArgumentError(f"tick_s must be > 0, got {tick_s}")
        self.tick_s = tick_s
        self.ticks = 0

    def now(self) -> float:
        return self.ticks * self.tick_s

    def advance(self, ticks: int = 1) -> None:
        self.ticks += ticks

    def reset(self) -> None:
        self.ticks = 0
