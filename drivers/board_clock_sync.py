"""Board-to-host clock estimation from time-sync round trips (NTP-style, fastest samples).

Each TIME_REQ / TIME_RESP round trip gives host send time ``T0``, host receive time ``T3`` and
the board's receive and transmit times ``t_rx``, ``t_tx`` (all in [s]). Then

    offset = ((t_rx - T0) + (t_tx - T3)) / 2      (board clock minus host clock)
    delay  = (T3 - T0) - (t_tx - t_rx)            (time on the wire and in the OS, both ways)

The error of ``offset`` is at most ``delay / 2`` and is smallest for the fastest round trips,
so :class:`ClockSync` keeps, in each of up to :attr:`ClockSync.bins` consecutive stretches of
its history, only the round trip with the smallest delay, and fits a straight line through
those: ``offset(t) = offset_s + drift * (t - ref_host_s)``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class SyncSample:
    """One round trip: host mid time [s], offset [s] (board − host), delay [s]."""

    host_s: float
    offset_s: float
    delay_s: float


@dataclass(frozen=True, slots=True)
class ClockEstimate:
    """Board clock in terms of the host clock: ``board = host + offset_s + drift * (host − ref_host_s)``.

    Attributes:
        offset_s: Board minus host clock at ``ref_host_s`` [s].
        drift_ppm: Rate of the board clock relative to the host clock minus 1, in [ppm].
        ref_host_s: Host time the offset refers to [s].
        min_delay_s: Smallest round-trip delay seen [s]; bounds the offset error by half of it.
        n_samples: Round trips in the history.
        n_used: Round trips the fit used (the fastest per stretch).
    """

    offset_s: float
    drift_ppm: float
    ref_host_s: float
    min_delay_s: float
    n_samples: int
    n_used: int

    def host_to_board(self, host_s: float) -> float:
        """Board time [s] at host time ``host_s``."""
        return host_s + self.offset_s + self.drift_ppm * 1e-6 * (host_s - self.ref_host_s)

    def board_to_host(self, board_s: float) -> float:
        """Host time [s] at board time ``board_s``."""
        d = self.drift_ppm * 1e-6
        return (board_s - self.offset_s + d * self.ref_host_s) / (1.0 + d)


class ClockSync:
    """History of round trips and the fit through the fastest of them.

    Args:
        history: Round trips kept (oldest dropped first).
        bins: Stretches of the history; the fastest round trip of each enters the fit.
        min_span_s: Drift is fitted only once the kept samples span this much host time [s];
            before, drift is 0 and the offset is that of the fastest round trip.
    """

    def __init__(self, history: int = 256, bins: int = 16, min_span_s: float = 2.0) -> None:
        self.samples: deque[SyncSample] = deque(maxlen=history)
        self.bins = bins
        self.min_span_s = min_span_s

    def reset(self) -> None:
        """Forget every round trip (the board clock restarted)."""
        self.samples.clear()

    def add(self, T0: float, T3: float, t_rx: float, t_tx: float) -> SyncSample | None:
        """Add one round trip (host send/receive, board receive/transmit, all [s]); None if
        it is inconsistent (negative delay beyond rounding, e.g. a response to an old request
        from before a board reset)."""
        delay = (T3 - T0) - (t_tx - t_rx)
        if T3 < T0 or t_tx < t_rx or delay < -1e-5:
            return None
        s = SyncSample(host_s=0.5 * (T0 + T3), offset_s=0.5 * ((t_rx - T0) + (t_tx - T3)), delay_s=max(0.0, delay))
        self.samples.append(s)
        return s

    def estimate(self) -> ClockEstimate | None:
        """The current estimate, or None before the first round trip."""
        if not self.samples:
            return None
        ordered = sorted(self.samples, key=lambda s: s.host_s)
        k = max(1, min(self.bins, len(ordered) // 4))
        used: list[SyncSample] = []
        for i in range(k):
            chunk = ordered[i * len(ordered) // k : (i + 1) * len(ordered) // k]
            used.append(min(chunk, key=lambda s: s.delay_s))
        min_delay = min(s.delay_s for s in ordered)
        span = used[-1].host_s - used[0].host_s
        if len(used) < 2 or span < self.min_span_s:
            best = min(used, key=lambda s: s.delay_s)
            return ClockEstimate(best.offset_s, 0.0, best.host_s, min_delay, len(ordered), 1)
        # weighted least squares of offset against host time; weight ~ 1 / (delay + 10 µs)^2
        w = [1.0 / (s.delay_s + 1e-5) ** 2 for s in used]
        sw = sum(w)
        t_ref = sum(wi * s.host_s for wi, s in zip(w, used, strict=True)) / sw
        o_ref = sum(wi * s.offset_s for wi, s in zip(w, used, strict=True)) / sw
        stt = sum(wi * (s.host_s - t_ref) ** 2 for wi, s in zip(w, used, strict=True))
        sto = sum(wi * (s.host_s - t_ref) * (s.offset_s - o_ref) for wi, s in zip(w, used, strict=True))
        slope = sto / stt if stt > 0 else 0.0
        return ClockEstimate(o_ref, slope * 1e6, t_ref, min_delay, len(ordered), len(used))
