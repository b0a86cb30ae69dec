"""Pairing the two cameras' observations by timestamp: :func:`match_by_time` pairs each
finger-camera observation with the fixed-camera observation closest in time, one to one, within
a tolerance (by default half a frame period, :func:`default_match_tolerance_s`), and reports the
rest as unmatched.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Generic, Protocol, TypeVar

from pbhw.errors import InvalidArgumentError


class Timestamped(Protocol):
    """Anything with a timestamp ``time`` in [s] (every pbhw sample)."""

    @property
    def time(self) -> float: ...


A = TypeVar("A", bound=Timestamped)
B = TypeVar("B", bound=Timestamped)


@dataclass(frozen=True, slots=True)
class TimeMatch(Generic[A, B]):
    """A finger-camera observation and the fixed-camera observation paired with it.

    Attributes:
        dt_s: ``fixed.time - finger.time``, [s].
    """

    finger: A
    fixed: B
    dt_s: float


@dataclass(frozen=True, slots=True)
class MatchResult(Generic[A, B]):
    """Pairs (in finger-time order) and the observations left without a partner."""

    pairs: list[TimeMatch[A, B]]
    unmatched_finger: list[A]
    unmatched_fixed: list[B]


def default_match_tolerance_s(rate_Hz: float) -> float:
    """Half a frame period at ``rate_Hz``, [s]: the default pairing tolerance."""
    if not rate_Hz > 0.0:
        raise InvalidArgumentError(f"rate_Hz must be > 0, got {rate_Hz}")
    return 0.5 / rate_Hz


def match_by_time(
    finger: Sequence[A],
    fixed: Sequence[B],
    tolerance_s: float,
    time_of_finger: Callable[[A], float] | None = None,
    time_of_fixed: Callable[[B], float] | None = None,
) -> MatchResult[A, B]:
    """Pair each finger-camera observation with the fixed-camera observation closest in time,
    one to one, within ``tolerance_s`` [s] (closest pairs first); report the rest as unmatched.

    Times are ``obs.time`` unless ``time_of_*`` say otherwise (e.g. host receive time when the
    two cameras' clocks differ). Observations with a non-finite time are unmatched.
    """
    t_a = [float(time_of_finger(o)) if time_of_finger else float(o.time) for o in finger]
    t_b = [float(time_of_fixed(o)) if time_of_fixed else float(o.time) for o in fixed]
    order_b = sorted((j for j in range(len(t_b)) if math.isfinite(t_b[j])), key=lambda j: t_b[j])
    sorted_t_b = [t_b[j] for j in order_b]
    candidates: list[tuple[float, int, int]] = []
    for i, ta in enumerate(t_a):
        if not math.isfinite(ta):
            continue
        lo = bisect.bisect_left(sorted_t_b, ta - tolerance_s)
        hi = bisect.bisect_right(sorted_t_b, ta + tolerance_s)
        candidates.extend((abs(sorted_t_b[k] - ta), i, order_b[k]) for k in range(lo, hi))
    candidates.sort()
    used_a: set[int] = set()
    used_b: set[int] = set()
    chosen: list[tuple[int, int]] = []
    for _, i, j in candidates:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            chosen.append((i, j))
    chosen.sort(key=lambda ij: t_a[ij[0]])
    return MatchResult(
        pairs=[TimeMatch(finger[i], fixed[j], t_b[j] - t_a[i]) for i, j in chosen],
        unmatched_finger=[o for i, o in enumerate(finger) if i not in used_a],
        unmatched_fixed=[o for j, o in enumerate(fixed) if j not in used_b],
    )
