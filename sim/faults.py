"""Fault injection for the mock devices, driven by the rig config's ``faults``.

A :class:`FaultInjector` holds the faults of one device (``FaultConfig.device`` equal to its
name) and answers, for a simulation time ``t_s``, whether a fault of a given kind applies. It
is generic: the cameras and the sensor board use ``drop``, ``late``, ``freeze`` and
``disconnect``; the arm uses ``reflex``; the wire-level board (``[board] transport = "wire"``,
:mod:`pbhw.sim.wire_board_rig`) uses ``board_reset``, ``cable_pull`` and ``garbage``.

Each fault is active in its window ``start_s <= t_s < start_s + duration_s`` (simulation time
in [s]). What ``probability`` means depends on the kind:

* **per-event kinds** (``drop``, ``late``): every sample inside the window is affected
  independently with ``probability`` (one Bernoulli draw per :meth:`FaultInjector.fires`
  call, i.e. per sample);
* **episode kinds** (``freeze``, ``disconnect``, ``reflex``, ``board_reset``, ``cable_pull``):
  the whole window happens, or not, with ``probability``, drawn once per fault when the
  injector is built;
* ``garbage``: the window always happens; ``probability`` is the per-byte bit-flip rate the
  wire board applies inside it.

Randomness comes only from the ``numpy.random.Generator`` passed in (a device's own stream
of :attr:`pbhw.sim.world.SimWorld.rngs`, or a child of it), and no draw is made when the
outcome is certain (probability 0 or 1), so the same seed and the same sequence of calls give
the same faults, bit for bit.

:class:`DelayLine` is the small queue the mocks use to deliver ``late`` samples.
"""

from __future__ import annotations

import heapq
import itertools
import zlib
from collections.abc import Iterable
from typing import TYPE_CHECKING, Generic, TypeVar

import numpy as np

from pbhw.errors import ConfigError, InvalidArgumentError
from pbhw.rig_config import FAULT_KINDS, FaultConfig

if TYPE_CHECKING:
    from pbhw.sim.world import SimWorld

EVENT_KINDS = ("drop", "late")
"""Kinds whose ``probability`` applies per sample."""

EPISODE_KINDS = ("freeze", "disconnect", "reflex", "board_reset", "cable_pull")
"""Kinds whose ``probability`` applies once per fault window."""

T = TypeVar("T")


def _check_kind(kind: str) -> None:
    if kind not in FAULT_KINDS:
        raise InvalidArgumentError(f"unknown fault kind {kind!r}; valid kinds: {list(FAULT_KINDS)}")


def device_rng(world: SimWorld, name: str) -> np.random.Generator:
    """The random stream of device ``name``: the world's stream of that name, or, for a name
    the world has no stream for, one derived deterministically from the rig seed and name."""
    rng = world.rngs.get(name)
    if rng is not None:
        return rng
    return np.random.default_rng([world.config.seed, zlib.crc32(name.encode())])


class FaultInjector:
    """The injected faults of one device.

    Args:
        faults: All faults of the rig (``RigConfig.faults``); only those whose ``device`` is
            ``device`` are kept.
        device: The device name the faults are addressed to (one of
            ``pbhw.rig_config.FAULT_DEVICES`` for the shipped mocks).
        rng: The random stream for probabilistic faults. It is only drawn from when a
            probability is strictly between 0 and 1.
        allowed_kinds: If given, a fault of another kind for this device raises
            :class:`~pbhw.errors.ConfigError` (e.g. ``reflex`` addressed to a camera).
    """

    def __init__(
        self,
        faults: Iterable[FaultConfig],
        device: str,
        rng: np.random.Generator,
        allowed_kinds: Iterable[str] | None = None,
    ) -> None:
        self.device = device
        self._rng = rng
        mine = tuple(f for f in faults if f.device == device)
        if allowed_kinds is not None:
            allowed = tuple(allowed_kinds)
            for i, f in enumerate(mine):
                if f.kind not in allowed:
                    raise ConfigError(
                        f"faults[{device}][{i}].kind",
                        f"{f.kind!r} does not apply to {device}; valid kinds: {list(allowed)}",
                    )
        self.faults: tuple[FaultConfig, ...] = mine
        # Episode faults: whether each window happens at all, drawn once, in config order.
        self._occurs = tuple(self._bernoulli(f.probability) if f.kind in EPISODE_KINDS else True for f in mine)
        self._onset_reported: set[int] = set()

    def _bernoulli(self, probability: float) -> bool:
        if probability >= 1.0:
            return True
        if probability <= 0.0:
            return False
        return bool(self._rng.random() < probability)

    @property
    def empty(self) -> bool:
        """True when no fault is configured for this device (every query is then False)."""
        return not self.faults

    def in_window(self, kind: str, t_s: float) -> FaultConfig | None:
        """The first configured fault of ``kind`` whose time window contains ``t_s`` [s],
        regardless of probability; None if there is none."""
        _check_kind(kind)
        for f in self.faults:
            if f.kind == kind and f.start_s <= t_s < f.start_s + f.duration_s:
                return f
        return None

    def active(self, kind: str, t_s: float) -> FaultConfig | None:
        """The first fault of ``kind`` in effect at ``t_s`` [s], or None.

        For episode kinds a window that lost its once-per-window draw is never in effect; for
        per-event kinds this is the window test only (use :meth:`fires` per sample).
        """
        _check_kind(kind)
        for i, f in enumerate(self.faults):
            if f.kind == kind and self._occurs[i] and f.start_s <= t_s < f.start_s + f.duration_s:
                return f
        return None

    def fires(self, kind: str, t_s: float) -> FaultConfig | None:
        """Whether a fault of ``kind`` hits the sample (or tick) at ``t_s`` [s].

        For per-event kinds each call inside the window draws once with the fault's
        probability; call it exactly once per sample. For episode kinds it equals
        :meth:`active`.
        """
        fault = self.active(kind, t_s)
        if fault is None or kind in EPISODE_KINDS:
            return fault
        return fault if self._bernoulli(fault.probability) else None

    def onset(self, kind: str, t_s: float) -> FaultConfig | None:
        """A fault of ``kind`` the first time it is found in effect, then never again.

        For edge-triggered faults such as the arm's ``reflex``: fires once per window, at the
        first query inside it.
        """
        _check_kind(kind)
        for i, f in enumerate(self.faults):
            if (
                f.kind == kind
                and i not in self._onset_reported
                and self._occurs[i]
                and f.start_s <= t_s < f.start_s + f.duration_s
            ):
                self._onset_reported.add(i)
                return f
        return None

    # -- conveniences for the sample-producing mocks ----------------------------------------
    def drops(self, t_s: float) -> bool:
        """Whether the sample at ``t_s`` [s] is lost (one draw per call)."""
        return self.fires("drop", t_s) is not None

    def delay_s(self, t_s: float) -> float:
        """Extra delivery delay in [s] of the sample at ``t_s`` (0 when not late; one draw)."""
        fault = self.fires("late", t_s)
        return 0.0 if fault is None else fault.delay_s

    def frozen(self, t_s: float) -> bool:
        """Whether the device is frozen (repeats its last output) at ``t_s`` [s]."""
        return self.active("freeze", t_s) is not None

    def disconnected(self, t_s: float) -> bool:
        """Whether the device's link is down at ``t_s`` [s]."""
        return self.active("disconnect", t_s) is not None


class DelayLine(Generic[T]):
    """Items waiting for their delivery time, released in delivery-time order.

    Items due at the same time come out in the order they were pushed.
    """

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, T]] = []
        self._counter = itertools.count()

    def __len__(self) -> int:
        return len(self._heap)

    def push(self, item: T, deliver_at_s: float) -> None:
        """Queue ``item`` for delivery at ``deliver_at_s`` [s] (host clock)."""
        heapq.heappush(self._heap, (deliver_at_s, next(self._counter), item))

    def pop_due(self, now_s: float, tolerance_s: float = 1e-9) -> list[T]:
        """Remove and return every item due at or before ``now_s`` [s], oldest due first."""
        out: list[T] = []
        while self._heap and self._heap[0][0] <= now_s + tolerance_s:
            out.append(heapq.heappop(self._heap)[2])
        return out

    def clear(self) -> None:
        """Forget every queued item."""
        self._heap.clear()
