"""Streaming proximity for the sensing loop: :class:`ProximityTracker` pairs each LED-on frame
with its LED-off neighbours as the frames' LED labels arrive and keeps the newest
:func:`~pbhw.sensing.proximity.contact_position` result.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

from pbhw.samples import ImageSample
from pbhw.sensing.led_sync import FrameLabel, LabelledFrame
from pbhw.sensing.proximity import ProximityConfig, ProximityResult, ProximityStatus, contact_position


class ProximityTracker:
    """Streaming p_c for the sensing loop: feed frames with their LED labels (from
    :class:`pbhw.sensing.led_sync.LedSync`), read the newest result.

    An on frame is evaluated once the next clean frame after it has arrived (its off
    neighbour after, if that is an off frame); MIXED / UNKNOWN / INCONSISTENT frames are
    skipped, never used as neighbours.

    Args:
        config: Proximity parameters.
    """

    def __init__(self, config: ProximityConfig | None = None) -> None:
        self.config = config or ProximityConfig()
        self._frames: dict[int, ImageSample] = {}
        self._last_off: ImageSample | None = None
        self._pending_on: list[ImageSample] = []
        self._latest: ProximityResult = ProximityResult(None, ProximityStatus.BAD_INPUT, "no frame yet")
        self.process_s: list[float] = []  # host processing time [s] of each evaluation

    @property
    def latest(self) -> ProximityResult:
        """The newest result."""
        return self._latest

    def latest_at(self, now_s: float) -> ProximityResult:
        """The newest result, or a BAD_INPUT "stale" one if its on frame is older than
        ``config.max_age_s`` at ``now_s`` [s]."""
        r = self._latest
        if r.seq >= 0 and now_s - r.time > self.config.max_age_s:
            return ProximityResult(None, ProximityStatus.BAD_INPUT, f"stale: {now_s - r.time:.3f} s old", r.time, r.seq)
        return r

    def add_frame(self, frame: ImageSample) -> None:
        """Keep a frame until its label arrives."""
        self._frames[frame.seq] = frame

    def add_labels(self, labels: Sequence[LabelledFrame]) -> list[ProximityResult]:
        """Feed labels (oldest first); returns the results computed (one per on frame whose
        neighbours are now known)."""
        out: list[ProximityResult] = []
        for lab in labels:
            frame = self._frames.pop(lab.seq, None)
            if frame is None:
                continue
            if lab.label is FrameLabel.OFF:
                # Every on frame since the previous off frame now has off frames on both sides.
                if self._last_off is not None:  # on frames before the first off frame are skipped
                    for on in self._pending_on:
                        out.append(self._evaluate(on, frame))
                self._pending_on = []
                self._last_off = frame
            elif lab.label is FrameLabel.ON:
                self._pending_on.append(frame)
        for seq in [s for s in self._frames if labels and s < labels[-1].seq - 64]:
            del self._frames[seq]
        return out

    def _evaluate(self, on: ImageSample, off_after: ImageSample | None) -> ProximityResult:
        t0 = time.perf_counter()
        result = contact_position(on, self._last_off, off_after, self.config)
        self.process_s.append(time.perf_counter() - t0)
        if len(self.process_s) > 10000:
            del self.process_s[:5000]
        self._latest = result
        return result
