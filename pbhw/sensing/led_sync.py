"""Label finger-camera frames LED-on / LED-off from the sensor board's edge reports.

The same code runs on the bench and in sim. The board reports each LED edge with its own
timestamp (board clock); a frame carries its mid-exposure time and exposure duration on the
host clock. Labelling:

1. **Clock map** board -> host, ``t_host = (t_board - offset_s) / (1 + drift_ppm * 1e-6)``:
   given (from a calibration or the rig config) or estimated from the edges themselves
   (:func:`estimate_clock_map`: a line through the edges' (board time, host receive time)
   pairs, fitted and then shifted down to the lower envelope, since transport only ever
   delays a report).
2. **Timing**: the edges, mapped to host time, give the LED state as a step function; the lit
   fraction of each frame's exposure interval ``[time - exposure_s / 2, time + exposure_s / 2]``
   labels it ON (1), OFF (0) or MIXED (anything between: exposed across an edge, dropped, never
   guessed). An edge within ``guard_s`` of either end of the interval also gives MIXED (the map
   is uncertain by about that much). A frame before the first edge, after the last one known to
   be covered, or across a gap in the edges' ``seq`` (a lost report) is UNKNOWN.
3. **Brightness phase**: the mean red level of each frame, which the LED raises when anything
   is within reach, must agree with the labels: an ON frame brighter than its OFF neighbours and
   vice versa. Where the on/off contrast is significant (nothing near the finger gives none: then
   the check is silent), a frame whose brightness contradicts its label is relabelled
   INCONSISTENT, and a run whose majority contradicts it says so in :class:`PhaseCheck`.

``python -m pbhw.sensing.led_sync --seconds 60`` runs the labelling over a stretch of the sim rig with
timing jitter and prints its accuracy against the mock's ground truth (:func:`sim_benchmark`).
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from pbhw.errors import InvalidArgumentError
from pbhw.samples import ImageSample, LedEdge


class FrameLabel(StrEnum):
    """What the LED did during a frame's exposure."""

    ON = "on"  # lit throughout
    OFF = "off"  # dark throughout
    MIXED = "mixed"  # an edge within the exposure (or too close to tell): drop the frame
    UNKNOWN = "unknown"  # no edge information covers the exposure
    INCONSISTENT = "inconsistent"  # timing says on/off, the frame's brightness says otherwise


@dataclass(frozen=True, slots=True)
class ClockMap:
    """Board clock -> host clock: ``t_host = (t_board - offset_s) / (1 + drift_ppm * 1e-6)``.

    Attributes:
        offset_s: Board time at host time 0 in [s].
        drift_ppm: Board clock rate minus host rate in [ppm].
        residual_s: Uncertainty of the map in [s] (RMS residual of the fit; 0 when given).
    """

    offset_s: float
    drift_ppm: float
    residual_s: float = 0.0

    def to_host_s(self, board_s: float) -> float:
        """Host time [s] of board time ``board_s`` [s]."""
        return (board_s - self.offset_s) / (1.0 + self.drift_ppm * 1e-6)

    def to_board_s(self, host_s: float) -> float:
        """Board time [s] of host time ``host_s`` [s]."""
        return host_s * (1.0 + self.drift_ppm * 1e-6) + self.offset_s


def estimate_clock_map(edges: Sequence[LedEdge]) -> ClockMap:
    """Fit the board -> host map from edges' (board ``time``, host ``host_time``) pairs.

    Least squares of board time on host time (rate and offset), then the offset is moved so
    that no edge arrives before it happened (the lower envelope of the transport delay).
    One edge gives the offset alone (no drift). Raises ValueError without edges.
    """
    if not edges:
        raise InvalidArgumentError("estimate_clock_map needs at least one LED edge")
    b = np.array([e.time for e in edges], dtype=float)
    h = np.array([e.host_time for e in edges], dtype=float)
    if len(edges) < 2 or float(np.ptp(h)) < 1e-3:
        return ClockMap(offset_s=float(np.max(b - h)), drift_ppm=0.0)
    keep = np.ones(len(h), dtype=bool)
    rate = 1.0
    for _ in range(3):  # refit on the reports nearest the lower envelope (least delayed)
        rate = float(np.polyfit(h[keep] - h[keep].mean(), b[keep] - b[keep].mean(), 1)[0])
        delay_s = h - (b - np.max(b - rate * h)) / rate  # >= 0
        keep = delay_s <= np.percentile(delay_s, 30) + 1e-4
        if keep.sum() < 2 or float(np.ptp(h[keep])) < 1e-3:
            break
    # b = rate * h + offset; the largest offset puts every edge at or before its receipt.
    offset_s = float(np.max(b - rate * h))
    residual = (b - offset_s) / rate - h  # <= 0: how much earlier than its receipt
    rms_s = float(np.sqrt(np.mean((residual - residual.mean()) ** 2)))
    return ClockMap(offset_s=offset_s, drift_ppm=(rate - 1.0) * 1e6, residual_s=rms_s)


@dataclass(frozen=True, slots=True)
class LabelledFrame:
    """One frame's label.

    Attributes:
        seq: The frame's ``seq``.
        time: Mid-exposure time in [s] (host clock).
        label: What the LED did during the exposure.
        on_fraction: Lit fraction of the exposure from the edge timing, in [0, 1]; NaN when
            unknown.
        mean_red: Mean red level of the frame in [8-bit counts].
        reason: Why the label is MIXED / UNKNOWN / INCONSISTENT ("" otherwise).
    """

    seq: int
    time: float
    label: FrameLabel
    on_fraction: float
    mean_red: float
    reason: str = ""


@dataclass(frozen=True, slots=True)
class PhaseCheck:
    """The brightness-phase check of a run of labelled frames.

    Attributes:
        contrast_counts: Median red level of ON minus OFF frames (neighbour-paired) in counts.
        noise_counts: Robust spread of that difference in counts.
        significant: Whether the contrast is large enough to check labels against.
        agree: Frames whose brightness agrees with their label (when significant).
        disagree: Frames whose brightness contradicts their label (when significant).
        inverted: True when most frames contradict their labels (a wrong clock map or an
            inverted LED): the labels of the run should not be trusted.
    """

    contrast_counts: float
    noise_counts: float
    significant: bool
    agree: int
    disagree: int
    inverted: bool


class LedTimeline:
    """The LED state over host time from the board's edge reports.

    Args:
        clock_map: Board -> host map; None: estimated from the edges given so far (refitted
            as edges arrive).
        guard_s: An edge closer than this to an exposure boundary [s] makes the frame MIXED.
    """

    def __init__(self, clock_map: ClockMap | None = None, guard_s: float = 2e-4) -> None:
        if not (math.isfinite(guard_s) and guard_s >= 0.0):
            raise InvalidArgumentError(f"guard_s must be finite and >= 0, got {guard_s}")
        self._given_map = clock_map
        self.guard_s = guard_s
        self._edges: list[LedEdge] = []
        self._map: ClockMap | None = clock_map
        self._host_s: list[float] = []
        self._dirty = False

    @property
    def clock_map(self) -> ClockMap | None:
        """The map in use (None before the first edge when estimating)."""
        self._refresh()
        return self._map

    def add_edges(self, edges: Sequence[LedEdge]) -> None:
        """Add edge reports (any order; duplicates by ``seq`` are ignored)."""
        known = {e.seq for e in self._edges}
        new = [e for e in edges if e.seq not in known]
        if new:
            self._edges.extend(new)
            self._edges.sort(key=lambda e: e.seq)
            self._dirty = True

    def _refresh(self) -> None:
        if not self._dirty:
            return
        if self._given_map is None and self._edges:
            self._map = estimate_clock_map(self._edges)
        m = self._map
        self._host_s = [] if m is None else [m.to_host_s(e.time) for e in self._edges]
        self._dirty = False

    @property
    def covered_until_s(self) -> float:
        """Host time [s] of the newest edge report's receipt (-inf without edges)."""
        return max((e.host_time for e in self._edges), default=-math.inf)

    def on_fraction(self, t0_s: float, t1_s: float, complete_until_s: float = math.inf) -> tuple[float, str]:
        """Lit fraction of ``[t0_s, t1_s]`` (host [s]) and "", or (NaN, reason) when the
        edges do not determine it: before the first edge, past ``complete_until_s`` (the host
        time up to which every edge has been reported; never before the newest receipt), or
        across a lost report. ``t1_s <= t0_s`` gives the state at ``t0_s``."""
        self._refresh()
        edges, host = self._edges, self._host_s
        if not edges:
            return math.nan, "no LED edges"
        if t0_s < host[0]:
            return math.nan, "before the first LED edge"
        if t1_s > max(complete_until_s, self.covered_until_s):
            return math.nan, "exposure not yet covered by edge reports"
        i0 = bisect.bisect_right(host, t0_s) - 1  # the edge in force at t0
        i1 = bisect.bisect_left(host, t1_s)  # first edge at or after t1
        span = edges[i0 : min(i1, len(edges) - 1) + 1]
        for a, b in itertools.pairwise(span):
            if b.seq != a.seq + 1:
                return math.nan, f"LED edge reports {a.seq + 1}..{b.seq - 1} lost"
            if b.on == a.on:
                return math.nan, f"LED edges {a.seq} and {b.seq} do not alternate"
        on = edges[i0].on
        if t1_s <= t0_s:
            return (1.0 if on else 0.0), ""
        lit_s, t_prev = 0.0, t0_s
        for k in range(i0 + 1, i1):
            if on:
                lit_s += host[k] - t_prev
            t_prev, on = host[k], edges[k].on
        if on:
            lit_s += t1_s - t_prev
        return min(1.0, max(0.0, lit_s / (t1_s - t0_s))), ""

    def nearest_edge_gap_s(self, t_s: float) -> float:
        """Distance [s] from ``t_s`` (host) to the nearest edge."""
        self._refresh()
        host = self._host_s
        i = bisect.bisect_left(host, t_s)
        return min((abs(host[j] - t_s) for j in (i - 1, i) if 0 <= j < len(host)), default=math.inf)

    def label(self, frame: ImageSample, complete_until_s: float = math.inf) -> LabelledFrame:
        """The timing label of one frame (no brightness check); never raises.

        Args:
            frame: The frame (``time`` mid-exposure on the host clock, ``exposure_s``).
            complete_until_s: Host time [s] up to which every edge has been reported.
        """
        mean_red = frame_mean_red(frame)
        try:
            half_s = 0.5 * float(frame.exposure_s)
            t0, t1 = frame.time - half_s, frame.time + half_s
            fraction, reason = self.on_fraction(t0, t1, complete_until_s)
            gap_s = min(self.nearest_edge_gap_s(t0), self.nearest_edge_gap_s(t1))
        except Exception as exc:  # a malformed frame never stops the loop
            return LabelledFrame(frame.seq, frame.time, FrameLabel.UNKNOWN, math.nan, mean_red, f"error: {exc}")
        if reason:
            return LabelledFrame(frame.seq, frame.time, FrameLabel.UNKNOWN, math.nan, mean_red, reason)
        guard = self.guard_s + 3.0 * (self._map.residual_s if self._map is not None else 0.0)
        if 0.0 < fraction < 1.0:
            return LabelledFrame(frame.seq, frame.time, FrameLabel.MIXED, fraction, mean_red, "LED edge in exposure")
        if gap_s < guard:
            return LabelledFrame(
                frame.seq, frame.time, FrameLabel.MIXED, fraction, mean_red, "LED edge at an exposure boundary"
            )
        label = FrameLabel.ON if fraction >= 1.0 else FrameLabel.OFF
        return LabelledFrame(frame.seq, frame.time, label, fraction, mean_red)


def frame_mean_red(frame: ImageSample) -> float:
    """Mean red level [8-bit counts] of a frame (every 4th pixel; NaN if unreadable)."""
    try:
        return float(np.asarray(frame.rgb)[::4, ::4, 0].mean())
    except Exception:
        return math.nan


def check_brightness_phase(
    labelled: Sequence[LabelledFrame], min_contrast_counts: float = 1.0, k_sigma: float = 4.0
) -> tuple[list[LabelledFrame], PhaseCheck]:
    """Check timing labels against the frames' own brightness (module doc, step 3).

    For each ON or OFF frame, its contrast is its mean red minus the mean of the nearest
    frames of the opposite label before and after it (sign flipped for OFF frames, so that
    agreement is positive). With the median contrast above ``min_contrast_counts`` [counts]
    and ``k_sigma`` times its robust spread, frames with a negative contrast beyond
    ``k_sigma`` spreads are relabelled INCONSISTENT.

    Returns:
        The labels (a new list) and the summary.
    """
    out = list(labelled)
    idx = [i for i, f in enumerate(out) if f.label in (FrameLabel.ON, FrameLabel.OFF) and math.isfinite(f.mean_red)]
    contrast: dict[int, float] = {}
    for pos, i in enumerate(idx):
        f = out[i]
        other = FrameLabel.OFF if f.label is FrameLabel.ON else FrameLabel.ON
        neighbours = []
        for step in (-1, 1):
            p = pos + step
            while 0 <= p < len(idx) and out[idx[p]].label is not other:
                p += step
            if 0 <= p < len(idx) and abs(p - pos) <= 4:
                neighbours.append(out[idx[p]].mean_red)
        if neighbours:
            c = f.mean_red - float(np.mean(neighbours))
            contrast[i] = c if f.label is FrameLabel.ON else -c
    if not contrast:
        return out, PhaseCheck(0.0, 0.0, False, 0, 0, False)
    values = np.array(list(contrast.values()))
    med = float(np.median(values))
    spread = float(1.4826 * np.median(np.abs(values - med))) + 1e-6
    significant = abs(med) > max(min_contrast_counts, k_sigma * spread)
    if not significant:
        return out, PhaseCheck(med, spread, False, 0, 0, False)
    inverted = med < 0.0
    agree = disagree = 0
    for i, c in contrast.items():
        bad = (c > 0.0) if inverted else (c < med - k_sigma * spread and c < 0.0)
        if bad:
            disagree += 1
            f = out[i]
            out[i] = LabelledFrame(
                f.seq, f.time, FrameLabel.INCONSISTENT, f.on_fraction, f.mean_red, "brightness contradicts LED timing"
            )
        else:
            agree += 1
    if inverted:  # the whole run is suspect
        out = [
            LabelledFrame(
                f.seq, f.time, FrameLabel.INCONSISTENT, f.on_fraction, f.mean_red, "brightness phase inverted"
            )
            if f.label in (FrameLabel.ON, FrameLabel.OFF)
            else f
            for f in out
        ]
    return out, PhaseCheck(med, spread, True, agree, disagree, inverted)


def label_frames(
    frames: Sequence[ImageSample],
    edges: Sequence[LedEdge],
    clock_map: ClockMap | None = None,
    guard_s: float = 2e-4,
    check_phase: bool = True,
) -> tuple[list[LabelledFrame], PhaseCheck]:
    """Label a run of frames from the edges reported meanwhile (module doc).

    Args:
        frames: Finger-camera frames, any order (returned in ``seq`` order).
        edges: The board's LED edge reports covering the frames.
        clock_map: Board -> host map; None to estimate it from ``edges``.
        guard_s: Edge-to-boundary margin [s] below which a frame is MIXED.
        check_phase: Run the brightness-phase check.
    """
    timeline = LedTimeline(clock_map, guard_s)
    timeline.add_edges(edges)
    labelled = [timeline.label(f) for f in sorted(frames, key=lambda f: f.seq)]
    if not check_phase:
        return labelled, PhaseCheck(0.0, 0.0, False, 0, 0, False)
    return check_brightness_phase(labelled)


class LedSync:
    """Streaming labelling for the sensing loop: feed frames and edges as they arrive, take
    labelled frames once edge reports cover their exposure (plus ``report_latency_s``).

    Args:
        clock_map: Board -> host map; None to estimate it from the edges.
        guard_s: See :class:`LedTimeline`.
        report_latency_s: How long [s] after an exposure ends an edge in it may still arrive.
        max_pending: Frames kept waiting at most (oldest are labelled UNKNOWN beyond it).
    """

    def __init__(
        self,
        clock_map: ClockMap | None = None,
        guard_s: float = 2e-4,
        report_latency_s: float = 0.0,
        max_pending: int = 64,
    ) -> None:
        self.timeline = LedTimeline(clock_map, guard_s)
        self.report_latency_s = report_latency_s
        self.max_pending = max_pending
        self._pending: list[ImageSample] = []
        self._last_seq = -1

    def add_edges(self, edges: Sequence[LedEdge]) -> None:
        """Add the board's edge reports (``board.led_edges()``)."""
        self.timeline.add_edges(edges)

    def add_frame(self, frame: ImageSample) -> None:
        """Queue a frame (one already seen by ``seq`` is ignored)."""
        if frame.seq <= self._last_seq or any(f.seq == frame.seq for f in self._pending):
            return
        self._pending.append(frame)

    def pop_labelled(self, now_s: float) -> list[LabelledFrame]:
        """Timing labels of the queued frames whose exposure ended at least
        ``report_latency_s`` before ``now_s`` [host s] (edge reports are then complete for
        it), oldest first; beyond ``max_pending`` the oldest are labelled anyway."""
        complete_until_s = now_s - self.report_latency_s
        self._pending.sort(key=lambda f: f.seq)
        ready: list[LabelledFrame] = []
        while self._pending and (
            self._pending[0].time + 0.5 * self._pending[0].exposure_s <= complete_until_s
            or len(self._pending) > self.max_pending
        ):
            f = self._pending.pop(0)
            ready.append(self.timeline.label(f, complete_until_s))
            self._last_seq = max(self._last_seq, f.seq)
        return ready
