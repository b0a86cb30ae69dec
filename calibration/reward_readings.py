"""Where the reward calibration's readings and references come from on a real link.

* :class:`BoardCounts`: fresh raw samples from a :class:`~pbhw.drivers.sensor_board_link.LinkedSensorBoard`
  (serial or CAN: the same session code), the counts before any calibration is applied;
* :class:`OperatorReference`: the bench operator, asked to set each reference angle and to
  confirm it is held.

The sim's reference setter is :class:`pbhw.sim.reward_references.SimJointReference`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from pbhw.drivers.sensor_board_link import LinkedSensorBoard
from pbhw.errors import CalibrationError


class BoardCounts:
    """Raw samples of a connected board link.

    Samples already received when :meth:`read_counts` is called are dropped, and so are the
    next ``settle_samples`` (taken while the object may still have been moving, or converted
    before it was set), so every sample returned was taken with the object held.

    Args:
        board: The connected link.
        settle_samples: Samples discarded after each call starts.
        timeout_s: Longest wait for the samples [s] (CalibrationError beyond).
    """

    def __init__(self, board: LinkedSensorBoard, settle_samples: int = 3, timeout_s: float = 3.0) -> None:
        self.board = board
        self.settle_samples = settle_samples
        self.timeout_s = timeout_s

    def read_counts(self, n: int) -> NDArray[np.int64]:
        """``n`` samples (n, 3) of (flex, pot, breaker) counts."""
        self.board.drain_raw()
        need = n + self.settle_samples
        got: list[tuple[int, int, int]] = []
        deadline = time.monotonic() + self.timeout_s
        while len(got) < need:
            if time.monotonic() > deadline:
                raise CalibrationError(
                    f"{self.board.name}: {len(got)} of {need} raw samples in {self.timeout_s} s; is the board "
                    f"streaming? (health: {self.board.health().detail})"
                )
            got.extend((s.flex, s.pot, s.breaker) for s in self.board.drain_raw())
            time.sleep(0.002)
        return np.array(got[self.settle_samples : need], dtype=np.int64)


class OperatorReference:
    """The bench operator sets each reference (prompted) and confirms it is held.

    Args:
        ask: Shows a prompt and returns the operator's answer (default: ``input``); an answer
            of ``q`` aborts the run with a CalibrationError.
    """

    def __init__(self, ask: Callable[[str], str] = input) -> None:
        self.ask = ask

    def hold(self, sensor: str, angle_rad: float) -> None:
        what = {
            "cap": f"open the cap lid to {math.degrees(angle_rad):.1f} deg (0 = closed)",
            "dial": f"turn the dial to {math.degrees(angle_rad):.1f} deg (0 = reset mark)",
            "breaker": "switch the breaker " + ("ON" if angle_rad > 0.0 else "OFF"),
        }[sensor]
        answer = self.ask(f"{what}, hold it there and press Enter (q to abort): ")
        if answer.strip().lower() == "q":
            raise CalibrationError(f"{sensor}: aborted by the operator; nothing was written")
