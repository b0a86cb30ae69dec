"""The breaker's debounced on state: a Schmitt trigger with debounce on the breaker's volts.

The sensor board reports ``breaker_on`` through it, so a rocker dithering around centre does
not chatter. In full: docs/sim.md.
"""

from __future__ import annotations

from pbhw.errors import InvalidArgumentError

BREAKER_ON_THRESHOLD_V = 3.0
"""The debounced state may switch on only at or above this voltage [V]."""
BREAKER_OFF_THRESHOLD_V = 1.5
"""The debounced state may switch off only at or below this voltage [V]."""
BREAKER_DEBOUNCE_S = 0.03
"""How long [s] the volts must stay beyond a threshold before ``breaker_on`` follows."""


class BreakerDebouncer:
    """Schmitt trigger with debounce on the breaker voltage.

    The state switches on after ``count`` consecutive samples at or above ``on_threshold_V``
    and off after ``count`` consecutive samples at or below ``off_threshold_V``; samples in
    between, or back on the current side, restart the count. The first sample sets the state
    directly (the board reads the breaker at power-up).

    Args:
        count: Consecutive samples needed to switch (>= 1).
        on_threshold_V, off_threshold_V: Thresholds in [V], ``off < on``.
    """

    def __init__(
        self,
        count: int,
        on_threshold_V: float = BREAKER_ON_THRESHOLD_V,
        off_threshold_V: float = BREAKER_OFF_THRESHOLD_V,
    ) -> None:
        if count < 1:
            raise InvalidArgumentError(f"count must be >= 1, got {count}")
        if not off_threshold_V < on_threshold_V:
            raise InvalidArgumentError(f"off_threshold_V {off_threshold_V} must be < on_threshold_V {on_threshold_V}")
        self.count = count
        self.on_threshold_V = on_threshold_V
        self.off_threshold_V = off_threshold_V
        self.state: bool | None = None
        self._run = 0

    def update(self, volts: float) -> bool:
        """Feed one sample in [V]; returns the debounced state."""
        if self.state is None:
            self.state = volts >= self.on_threshold_V
            return self.state
        towards_other = volts <= self.off_threshold_V if self.state else volts >= self.on_threshold_V
        self._run = self._run + 1 if towards_other else 0
        if self._run >= self.count:
            self.state = not self.state
            self._run = 0
        return self.state

    def reset(self) -> None:
        """Forget the state (as at power-up)."""
        self.state = None
        self._run = 0
