"""Finger-vision proximity: the contact position p_c from an LED-on frame and its LED-off
neighbours (paper section III-C). The same code runs on the bench and in sim.

The finger LED lights only surfaces within about 1 cm of the skin, so the red channel of an
on frame minus that of the off frames just before and after it is the LED's light alone
(ambient light and the scene cancel)::

    score = (R_on - (R_off_before + R_off_after) / 2) / gain_counts        (H, W), ~[0, 1]

``gain_counts`` is the red increase of a surface pressed on the skin (calibration; the sim
default equals the mock's ``CameraConfig.led_gain_counts``). The score is smoothed
(``blur_px`` box filter, which takes the per-pixel noise down by that factor), thresholded
at ``threshold``, cleaned by a morphological opening (``open_px`` square: isolated noise
pixels and thin slivers go), and the contact position is the grey-scale centre of mass of
the score over what is left::

    p_c = sum(score * (u, v)) / sum(score)      over the kept pixels, in [px]

(OpenCV pixel-centre convention: (0, 0) is the centre of the top-left pixel, u right, v
down) or None when fewer than ``min_area_px`` pixels are kept: nothing within reach.

Default threshold 0.05: in the sim LED model (``pbhw.sim.mock_camera``: 150 counts at the
skin, e-folding 3.5 mm, nothing beyond 15 mm) a surface 9.6 mm from the skin scores 0.05, so
"above threshold" is "within about 1 cm". The noise of the score is the camera noise
(2 counts) times sqrt(1.5) / 150 per pixel = 0.016, 0.005 after the 3x3 blur: the threshold
is 9 sigma above it, and a surface at 1.2 cm or more (score <= 0.028) never passes. On the
bench it comes from the LED-threshold calibration.

Bad input never raises in the loop: :func:`contact_position` returns a
:class:`ProximityResult` with ``p_c`` None and a ``reason`` for a missing or stale frame or
neighbour, frames of different sizes, a black frame (no signal) or a saturated one.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum

import cv2
import numpy as np
from numpy.typing import NDArray

from pbhw.led_sync import FrameLabel, LabelledFrame
from pbhw.samples import ImageSample

DEFAULT_GAIN_COUNTS = 125.0
"""Red increase [8-bit counts] of a surface on the skin (= sim ``led_gain_counts x image_gain``)."""
DEFAULT_THRESHOLD = 0.05
"""Score threshold: a surface about 1 cm from the skin in the sim model (module doc)."""


class ProximityStatus(StrEnum):
    """Outcome of one proximity computation."""

    CONTACT = "contact"  # something within reach: p_c is set
    NOTHING_NEAR = "nothing_near"  # valid frames, nothing within about 1 cm
    BAD_INPUT = "bad_input"  # missing, stale, mismatched, black or saturated frames


@dataclass(frozen=True)
class ProximityConfig:
    """Parameters of the proximity image (module doc).

    Attributes:
        gain_counts: Red increase of a surface on the skin [8-bit counts] (calibration).
        threshold: Score threshold, in units of ``gain_counts`` (calibration).
        blur_px: Box-filter size [px] before thresholding (1: none).
        open_px: Morphological opening kernel size [px] (1: none).
        min_area_px: Fewest kept pixels for a contact [px].
        contact_depth_m: Depth [m] of the contact patch: only surfaces within this distance of
            the nearest one enter the centre of mass (0: the threshold alone decides).
        falloff_m: e-folding distance [m] of the LED light with distance from the skin
            (calibration; default the sim model's), to turn ``contact_depth_m`` into a score.
        max_neighbour_gap_s: Largest time [s] between the on frame and an off neighbour.
        require_both_neighbours: Only score an on frame between two off frames (the
            minimum of the two differences cancels motion; one difference does not).
        max_age_s: Largest age [s] of the on frame at ``now_s`` (stale beyond).
        black_level_counts: A frame whose mean over all channels is below this is black.
        saturated_fraction: A frame with more than this fraction of pixels at 255 in every
            channel is saturated.
    """

    gain_counts: float = DEFAULT_GAIN_COUNTS
    threshold: float = DEFAULT_THRESHOLD
    blur_px: int = 3
    open_px: int = 3
    min_area_px: int = 60
    contact_depth_m: float = 0.002
    falloff_m: float = 0.0035
    max_neighbour_gap_s: float = 0.1
    require_both_neighbours: bool = True
    max_age_s: float = 0.2
    black_level_counts: float = 2.0
    saturated_fraction: float = 0.5

    def __post_init__(self) -> None:
        if not (np.isfinite(self.gain_counts) and self.gain_counts > 0.0):
            raise ValueError(f"gain_counts must be finite and > 0, got {self.gain_counts}")
        if not (np.isfinite(self.threshold) and 0.0 < self.threshold < 1.0):
            raise ValueError(f"threshold must be in (0, 1), got {self.threshold}")
        for name in ("blur_px", "open_px", "min_area_px"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


@dataclass(frozen=True)
class ProximityResult:
    """The contact position of one on frame.

    Attributes:
        p_c: Contact position (u, v) in [px] in the finger image, or None.
        status: Contact, nothing near, or bad input.
        reason: Why ``p_c`` is None ("" with a contact).
        time: Mid-exposure time [s] of the on frame (NaN if there was none).
        seq: The on frame's ``seq`` (-1 if none).
        area_px: Pixels kept after thresholding and opening.
        peak_score: Largest smoothed score (0 when not computed).
        score: The smoothed proximity image (H, W) float32, when asked for.
    """

    p_c: tuple[float, float] | None
    status: ProximityStatus
    reason: str = ""
    time: float = float("nan")
    seq: int = -1
    area_px: int = 0
    peak_score: float = 0.0
    score: NDArray[np.float32] | None = field(default=None, repr=False)


def _red(frame: ImageSample) -> NDArray[np.uint8]:
    return np.ascontiguousarray(np.asarray(frame.rgb)[..., 0])


def _frame_problem(frame: ImageSample, config: ProximityConfig) -> str:
    """Why a frame is unusable ("" if usable)."""
    rgb = np.asarray(frame.rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8 or rgb.size == 0:
        return f"frame {frame.seq}: not an (H, W, 3) uint8 image"
    img = np.ascontiguousarray(rgb)
    if sum(cv2.mean(img)[:3]) / 3.0 < config.black_level_counts:
        return f"frame {frame.seq}: black"
    white = cv2.countNonZero(cv2.inRange(img, _WHITE, _WHITE))
    if white > config.saturated_fraction * img.shape[0] * img.shape[1]:
        return f"frame {frame.seq}: saturated"
    return ""


_WHITE = np.array([255, 255, 255], dtype=np.uint8)


def proximity_score(
    on: NDArray[np.uint8], offs: Sequence[NDArray[np.uint8]], gain_counts: float, blur_px: int = 3
) -> NDArray[np.float32]:
    """Smoothed score image (H, W) float32: how much redder the on frame is than its off
    neighbours, over ``gain_counts`` (module doc). Inputs are (H, W) uint8 red channels.

    With both neighbours the score is the smaller of the two differences: the LED makes the
    on frame brighter than the frames before *and* after it, while a moving edge makes it
    brighter than one and darker than the other (intensity changes monotonically through the
    three exposures), so motion does not read as proximity."""
    score = np.asarray(cv2.subtract(on, offs[0], dtype=cv2.CV_32F), dtype=np.float32)
    for off in offs[1:]:
        score = np.minimum(score, np.asarray(cv2.subtract(on, off, dtype=cv2.CV_32F), dtype=np.float32))
    if blur_px > 1:
        score = np.asarray(cv2.blur(score, (blur_px, blur_px)), dtype=np.float32)
    score *= np.float32(1.0 / gain_counts)
    return score


def contact_from_score(score: NDArray[np.float32], config: ProximityConfig) -> tuple[tuple[float, float] | None, int]:
    """Threshold, open and take the grey-scale centre of mass of a score image: (p_c (u, v)
    in [px] or None, pixels kept)."""
    level = config.threshold
    if config.contact_depth_m > 0.0:
        # The contact patch is what lies within contact_depth_m of the nearest surface: light
        # within exp(-contact_depth / falloff) of the peak. Other surfaces inside the near
        # field then do not pull p_c off the contact.
        level = max(level, math.exp(-config.contact_depth_m / config.falloff_m) * float(score.max()))
    mask: NDArray[np.uint8] = (score > np.float32(level)).view(np.uint8)
    if config.open_px > 1:
        kernel = np.ones((config.open_px, config.open_px), np.uint8)
        mask = np.asarray(cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel), dtype=np.uint8)
    area = int(cv2.countNonZero(mask))
    if area < config.min_area_px:
        return None, area
    weights = cv2.multiply(score, mask, dtype=cv2.CV_32F)
    m = cv2.moments(weights)
    if m["m00"] <= 0.0:
        return None, area
    return (float(m["m10"] / m["m00"]), float(m["m01"] / m["m00"])), area


def contact_position(
    on: ImageSample | None,
    off_before: ImageSample | None,
    off_after: ImageSample | None,
    config: ProximityConfig | None = None,
    now_s: float | None = None,
    keep_score: bool = False,
) -> ProximityResult:
    """p_c from an on frame and its off neighbours (either may be missing, not both); never
    raises.

    Args:
        on: The LED-on frame.
        off_before, off_after: The nearest LED-off frames before and after it.
        config: Parameters; defaults from sim.
        now_s: Host time [s] now, for the staleness check (None: not checked).
        keep_score: Return the score image too.
    """
    cfg = config or ProximityConfig()
    if on is None:
        return ProximityResult(None, ProximityStatus.BAD_INPUT, "no LED-on frame")
    t_on, seq = float(on.time), int(on.seq)

    def bad(reason: str) -> ProximityResult:
        return ProximityResult(None, ProximityStatus.BAD_INPUT, reason, t_on, seq)

    try:
        if now_s is not None and now_s - t_on > cfg.max_age_s:
            return bad(f"stale: on frame {now_s - t_on:.3f} s old")
        offs = [f for f in (off_before, off_after) if f is not None and abs(f.time - t_on) <= cfg.max_neighbour_gap_s]
        if not offs:
            return bad("no LED-off neighbour within reach")
        for f in (on, *offs):
            problem = _frame_problem(f, cfg)
            if problem:
                return bad(problem)
        shape = np.asarray(on.rgb).shape
        if any(np.asarray(f.rgb).shape != shape for f in offs):
            return bad("frames of different sizes")
        if cfg.require_both_neighbours and len(offs) < 2:
            return bad("needs LED-off frames on both sides (a single difference reads motion as proximity)")
        score = proximity_score(_red(on), [_red(f) for f in offs], cfg.gain_counts, cfg.blur_px)
        p_c, area = contact_from_score(score, cfg)
        peak = float(score.max())
    except Exception as exc:  # never raise in the loop
        return bad(f"error: {type(exc).__name__}: {exc}")
    kept = score if keep_score else None
    if p_c is None:
        return ProximityResult(None, ProximityStatus.NOTHING_NEAR, "nothing within reach", t_on, seq, area, peak, kept)
    return ProximityResult(p_c, ProximityStatus.CONTACT, "", t_on, seq, area, peak, kept)


class ProximityTracker:
    """Streaming p_c for the sensing loop: feed frames with their LED labels (from
    :class:`pbhw.led_sync.LedSync`), read the newest result.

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
