"""Finger-vision proximity: the contact position p_c [px] from an LED-on frame and its LED-off
neighbours (paper section III-C); the same code on the bench and in sim.

The LED lights only surfaces within about 1 cm of the skin, so the red rise of an on frame over
the off frames before and after it is the LED's light alone. That score (``gain_counts`` = a
surface on the skin) is smoothed, thresholded (``threshold``, "within about 1 cm"), gated by
colour (a fast-moving part raises green as well as red; the LED little green) and opened; p_c is
the skin's centre of pressure over the surfaces within ``contact_band_m`` of the nearest one,
their gap read through the LED's exponential falloff ``falloff_m``. Pixels are OpenCV
pixel-centre coordinates (u right, v down).

:func:`contact_position` never raises in the loop: bad input (a missing, stale, black or
saturated frame, frames of different sizes) gives ``p_c`` None and a ``reason``.

The score image is in :mod:`pbhw.sensing.proximity_score`, the streaming tracker for the
sensing loop in :mod:`pbhw.sensing.proximity_tracker`. The formulation, its figures and why:
docs/proximity.md.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum

import cv2
import numpy as np
from numpy.typing import NDArray

from pbhw.errors import InvalidArgumentError
from pbhw.samples import ImageSample
from pbhw.sensing.proximity_score import ColourSelect, raw_score, smooth_score

DEFAULT_GAIN_COUNTS = 125.0
"""Red increase [8-bit counts] of a surface on the skin (= sim ``led_gain_counts x image_gain``)."""
DEFAULT_THRESHOLD = 0.05
"""Score threshold: a surface about 1 cm from the skin in the sim model (module doc)."""
DEFAULT_CONTACT_BAND_M = 0.001
"""Conformance depth ``b`` [m] of the skin in the centre of pressure (module doc): a 1 mm
indentation of the silicone skin under a firm press."""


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
        contact_band_m: Conformance depth ``b`` [m] of the skin: surfaces within this distance
            of the nearest one enter the centre of pressure (module doc).
        falloff_m: e-folding distance [m] of the LED light with distance from the skin
            (calibration; default the sim model's), to turn scores into gaps.
        motion_tolerance_counts: ``tau`` of the score [8-bit counts] (module doc): about 1.4 x
            the camera's pixel noise; 0 gives the plain minimum of the two differences.
        green_fraction_max: Colour gate (module doc): a pixel whose green increase exceeds
            this fraction of its red increase (plus ``green_noise_counts``) is not LED light
            (the LED's own green is 12 % of its red in sim; calibration on the bench); 0: no
            gate.
        green_noise_counts: Allowance [8-bit counts] for the noise of the smoothed green
            difference in the colour gate (about 4 sigma at 2 counts of pixel noise).
        select_by_colour: Colour-guided neighbour where the off frames disagree (module doc).
        led_colour_fraction: The LED's green and blue rise as a fraction of its red rise (the
            sim model's 12 %; calibration on the bench).
        select_margin_counts: How much better [8-bit counts] one off frame must predict the
            on frame's green and blue to be taken (about 6 sigma of the difference of two 3x3
            mean residuals at 2 counts of pixel noise: noise alone never decides).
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
    open_px: int = 5
    min_area_px: int = 60
    contact_band_m: float = DEFAULT_CONTACT_BAND_M
    falloff_m: float = 0.0035
    motion_tolerance_counts: float = 3.0
    green_fraction_max: float = 0.35
    green_noise_counts: float = 3.0
    select_by_colour: bool = False
    led_colour_fraction: float = 0.12
    select_margin_counts: float = 8.0
    max_neighbour_gap_s: float = 0.1
    require_both_neighbours: bool = True
    max_age_s: float = 0.2
    black_level_counts: float = 2.0
    saturated_fraction: float = 0.5

    def __post_init__(self) -> None:
        if not (np.isfinite(self.gain_counts) and self.gain_counts > 0.0):
            raise InvalidArgumentError(f"gain_counts must be finite and > 0, got {self.gain_counts}")
        if not (np.isfinite(self.threshold) and 0.0 < self.threshold < 1.0):
            raise InvalidArgumentError(f"threshold must be in (0, 1), got {self.threshold}")
        for name in ("blur_px", "open_px", "min_area_px"):
            if getattr(self, name) < 1:
                raise InvalidArgumentError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("contact_band_m", "falloff_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0.0):
                raise InvalidArgumentError(f"{name} must be finite and > 0 [m], got {value}")
        if not (np.isfinite(self.green_fraction_max) and self.green_fraction_max >= 0.0):
            raise InvalidArgumentError(f"green_fraction_max must be finite and >= 0, got {self.green_fraction_max}")
        if not (np.isfinite(self.green_noise_counts) and self.green_noise_counts >= 0.0):
            raise InvalidArgumentError(
                f"green_noise_counts must be finite and >= 0 [counts], got {self.green_noise_counts}"
            )
        if not (np.isfinite(self.led_colour_fraction) and 0.0 <= self.led_colour_fraction < 1.0):
            raise InvalidArgumentError(f"led_colour_fraction must be in [0, 1), got {self.led_colour_fraction}")
        if not (np.isfinite(self.select_margin_counts) and self.select_margin_counts >= 0.0):
            raise InvalidArgumentError(
                f"select_margin_counts must be finite and >= 0 [counts], got {self.select_margin_counts}"
            )
        tau = self.motion_tolerance_counts
        if not (np.isfinite(tau) and 0.0 <= tau <= 60.0):
            raise InvalidArgumentError(f"motion_tolerance_counts must be in [0, 60] counts, got {tau}")


TASK_PROXIMITY: dict[str, ProximityConfig] = {
    # The rocker's end, pressed first, is an edge moving over brighter surfaces (module doc).
    "turn_breaker": ProximityConfig(select_by_colour=True),
}
"""Per-task proximity defaults where they differ from :class:`ProximityConfig`'s."""


def proximity_config_for_task(task: str) -> ProximityConfig:
    """The proximity defaults of ``task`` (:data:`TASK_PROXIMITY`, else the plain defaults)."""
    return TASK_PROXIMITY.get(task, ProximityConfig())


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


def _channel(frame: ImageSample, index: int) -> NDArray[np.uint8]:
    """One colour channel (H, W) of a frame, contiguous."""
    return np.asarray(cv2.extractChannel(np.asarray(frame.rgb), index), dtype=np.uint8)


def _red(frame: ImageSample) -> NDArray[np.uint8]:
    return _channel(frame, 0)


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


def near_field_mask(
    score: NDArray[np.float32],
    config: ProximityConfig,
    colour: tuple[NDArray[np.uint8], Sequence[NDArray[np.uint8]]] | None = None,
) -> NDArray[np.uint8]:
    """Pixels (H, W) uint8 0/1 of the near field: smoothed ``score`` above the threshold, not
    failing the colour gate (with ``colour``: the on frame's and its neighbours' RGB images
    (H, W, 3), module doc), opened by an ``open_px`` square. All zero when fewer than
    ``min_area_px`` pixels pass the threshold (nothing more is computed then)."""
    mask: NDArray[np.uint8] = (score > np.float32(config.threshold)).view(np.uint8)
    if cv2.countNonZero(mask) < config.min_area_px:
        return np.zeros_like(mask)
    if colour is not None and config.green_fraction_max > 0.0:
        # The gate is computed in the box of the candidate pixels only.
        x0, y0, w, h = cv2.boundingRect(mask)
        box = (slice(y0, y0 + h), slice(x0, x0 + w))
        on_rgb, offs_rgb = colour
        offs_g = [cv2.extractChannel(f[box], 1) for f in offs_rgb]
        brightest = offs_g[0] if len(offs_g) == 1 else cv2.max(offs_g[0], offs_g[1])
        rise_counts = cv2.boxFilter(
            cv2.subtract(cv2.extractChannel(on_rgb[box], 1), brightest, dtype=cv2.CV_16S),
            cv2.CV_32F,
            (config.blur_px, config.blur_px),
        )  # the smaller green difference, smoothed like the score [counts]
        limit = cv2.addWeighted(
            score[box], config.green_fraction_max * config.gain_counts, score[box], 0.0, config.green_noise_counts
        )
        not_led = cv2.compare(rise_counts, limit, cv2.CMP_GT)
        mask = mask.copy()
        mask[box] = cv2.bitwise_and(mask[box], cv2.bitwise_not(not_led))
    if config.open_px > 1:
        kernel = np.ones((config.open_px, config.open_px), np.uint8)
        mask = np.asarray(cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel), dtype=np.uint8)
    return mask


def centre_of_pressure(
    raw: NDArray[np.float32], mask: NDArray[np.uint8], reference: float, config: ProximityConfig
) -> tuple[float, float] | None:
    """The skin's centre of pressure (u, v) [px] over the ``mask`` pixels of an unsmoothed
    score image (module doc), the nearest surface scoring ``reference``; None without weight.

    ``w = b + lambda (ln raw - ln reference)`` is positive only where ``raw`` exceeds
    ``reference exp(-b / lambda)``, so only those pixels are weighed."""
    level = float(reference) * math.exp(-config.contact_band_m / config.falloff_m)
    x0, y0, width, height = cv2.boundingRect(mask)
    if width == 0 or height == 0:
        return None
    # (b - (gap - gap_min)) / lambda = ln(raw / level), 0 below the level; in the mask's box
    # only (no full-frame temporaries).
    w = np.asarray(cv2.max(raw[y0 : y0 + height, x0 : x0 + width], level), dtype=np.float32)
    cv2.log(w, dst=w)
    w -= np.float32(math.log(level))
    # (Not in place: with dst=w, OpenCV leaves the pixels outside the mask as they are.)
    w = np.asarray(cv2.bitwise_and(w, w, mask=np.ascontiguousarray(mask[y0 : y0 + height, x0 : x0 + width])))
    m = cv2.moments(w)
    if m["m00"] <= 0.0:
        return None
    return x0 + float(m["m10"] / m["m00"]), y0 + float(m["m01"] / m["m00"])


def contact_from_score(
    score: NDArray[np.float32],
    config: ProximityConfig,
    raw: NDArray[np.float32] | None = None,
    colour: tuple[NDArray[np.uint8], Sequence[NDArray[np.uint8]]] | None = None,
) -> tuple[tuple[float, float] | None, int]:
    """The near field of a smoothed score image and its centre of pressure: (p_c (u, v) in
    [px] or None, near-field pixels). ``raw`` is the unsmoothed score the weights come from
    (default: ``score`` itself); ``colour`` the RGB images for the colour gate (on frame, off
    neighbours; None: no gate)."""
    mask = near_field_mask(score, config, colour)
    area = int(cv2.countNonZero(mask))
    if area < config.min_area_px:
        return None, area
    _, peak, _, _ = cv2.minMaxLoc(score, mask)
    # A surface on the skin scores 1 (gain_counts' definition): the clip keeps the noise of
    # the maximum from shrinking the band when touching.
    reference = min(float(peak), 1.0)
    if reference <= 0.0:
        return None, area
    return centre_of_pressure(score if raw is None else raw, mask, reference, config), area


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
        colour = (np.asarray(on.rgb), [np.asarray(f.rgb) for f in offs])
        select = (
            ColourSelect(
                colour[0], colour[1], cfg.led_colour_fraction, cfg.select_margin_counts, cfg.threshold * cfg.gain_counts
            )
            if cfg.select_by_colour
            else None
        )
        raw = raw_score(_red(on), [_red(f) for f in offs], cfg.gain_counts, cfg.motion_tolerance_counts, select)
        score = smooth_score(raw, cfg.blur_px)
        p_c, area = contact_from_score(score, cfg, raw, colour)
        peak = float(score.max())
    except Exception as exc:  # never raise in the loop
        return bad(f"error: {type(exc).__name__}: {exc}")
    kept = score if keep_score else None
    if p_c is None:
        return ProximityResult(None, ProximityStatus.NOTHING_NEAR, "nothing within reach", t_on, seq, area, peak, kept)
    return ProximityResult(p_c, ProximityStatus.CONTACT, "", t_on, seq, area, peak, kept)
