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
    """Raw samples of a connected board link, all taken with the object held.

    A sample counts only if the board took it at least ``settle_s`` after :meth:`read_counts`
    was called (its board timestamp against the link's board-clock estimate): samples still in
    transit from before the object was set, however late the host reads them, never count.

    Args:
        board: The connected link.
        settle_s: Time after the call before samples count [s] (the object comes to rest).
        timeout_s: Longest wait for the samples [s] (CalibrationError beyond).
        now_s: The link's host clock [s] (the default of :class:`LinkedSensorBoard`).
    """

    def __init__(
        self,
        board: LinkedSensorBoard,
        settle_s: float = 0.015,
        timeout_s: float = 3.0,
        now_s: Callable[[], float] = time.monotonic,
    ) -> None:
        self.board = board
        self.settle_s = settle_s
        self.timeout_s = timeout_s
        self.now_s = now_s

    def _fail(self, what: str) -> CalibrationError:
        return CalibrationError(
            f"{self.board.name}: {what} within {self.timeout_s} s; is the board streaming? "
            f"(health: {self.board.health().detail})"
        )

    def read_counts(self, n: int) -> NDArray[np.int64]:
        """``n`` samples (n, 3) of (flex, pot, breaker) counts."""
        t_call = self.now_s()
        deadline = time.monotonic() + self.timeout_s
        estimate = self.board.clock_estimate()
        while estimate is None:
            if time.monotonic() > deadline:
                raise self._fail("no board-clock estimate (time sync)")
            time.sleep(0.005)
            estimate = self.board.clock_estimate()
        start_us = round(estimate.host_to_board(t_call + self.settle_s) * 1e6) & _U32
        got: list[tuple[int, int, int]] = []
        while len(got) < n:
            if time.monotonic() > deadline:
                raise self._fail(f"{len(got)} of {n} raw samples")
            for s in self.board.drain_raw():
                if (s.board_us - start_us) & _U32 < _HALF_U32:  # taken at or after start (u32 wrap)
                    got.append((s.flex, s.pot, s.breaker))
            time.sleep(0.002)
        return np.array(got[:n], dtype=np.int64)


_U32 = 0xFFFFFFFF
_HALF_U32 = 1 << 31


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
