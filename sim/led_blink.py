"""The sensor board's LED blink timing: the half periods of a pattern and the lit fraction of
an interval.

A pattern is on for ``duty * period_s``, off for the rest; with ``pseudo_random`` each half
period is lengthened by ``PRBS_STRETCH`` of itself when the next bit of a 16-bit LFSR
(:func:`lfsr16_bits`, the firmware's sequence) is 1. In full: docs/sim.md.
"""

from __future__ import annotations

from collections.abc import Iterator

from pbhw.interfaces import LedPattern

PRBS_STRETCH = 0.5
"""Fraction by which a pseudo-random LED half period is lengthened when its bit is 1."""


def lfsr16_bits(seed: int) -> Iterator[int]:
    """Endless bits of a maximal-length 16-bit Galois LFSR (polynomial x^16+x^14+x^13+x^11+1,
    taps 0xB400, period 65535), the sequence the board firmware uses.

    The state starts at ``seed & 0xFFFF`` (1 if that is 0); each step yields the low bit and
    shifts.
    """
    state = seed & 0xFFFF or 1
    while True:
        bit = state & 1
        state >>= 1
        if bit:
            state ^= 0xB400
        yield bit


def led_half_periods_s(pattern: LedPattern) -> Iterator[float]:
    """Durations in [s] of the LED's half periods, on first: on, off, on, ..."""
    on_s = pattern.duty * pattern.period_s
    off_s = pattern.period_s - on_s
    bits = lfsr16_bits(pattern.seed) if pattern.pseudo_random else None
    on = True
    while True:
        half_s = on_s if on else off_s
        if bits is not None and next(bits):
            half_s *= 1.0 + PRBS_STRETCH
        yield half_s
        on = not on


def lit_fraction(switches: list[tuple[float, bool]], t0_s: float, t1_s: float) -> float:
    """Lit fraction of ``[t0_s, t1_s]`` [s] for a light switching at ``switches`` ((time [s],
    on), sorted by time; off before the first)."""
    on = False
    for t_s, state in switches:
        if t_s > t0_s:
            break
        on = state
    if t1_s <= t0_s:
        return 1.0 if on else 0.0
    lit_s = 0.0
    t_prev = t0_s
    for t_s, state in switches:
        if t_s <= t0_s:
            continue
        if t_s >= t1_s:
            break
        if on:
            lit_s += t_s - t_prev
        t_prev, on = t_s, state
    if on:
        lit_s += t1_s - t_prev
    return min(1.0, max(0.0, lit_s / (t1_s - t0_s)))
