"""The proximity score image: how much redder an LED-on frame is than its LED-off neighbours,
over ``gain_counts`` (a surface on the skin scores 1); the image :mod:`pbhw.sensing.proximity`
thresholds. With ``d_b``, ``d_a`` the red differences to the off frames before and after [counts]
and ``tau`` the motion tolerance:

    raw   = (min(d_b, d_a) + tent(|d_b - d_a| / 2)) / gain_counts          (H, W), ~[0, 1]
    tent(x) = x for x <= tau,  2 tau - x for tau < x < 2 tau,  0 beyond

the mean of the two differences where the off frames agree, their minimum where the scene moved.
The colour-guided neighbour (:class:`ColourSelect`) takes instead, where the off frames
disagree, the difference to the one that predicts the on frame's green and blue clearly better.
Inputs are (H, W) uint8 red channels. The formulation and why: docs/proximity.md.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray

_BAND_KERNEL = np.ones((3, 3), np.uint8)


class ColourSelect(NamedTuple):
    """What :func:`raw_score` needs for the colour-guided neighbour (module doc).

    Attributes:
        on_rgb: The on frame (H, W, 3) uint8.
        offs_rgb: Its two off neighbours (H, W, 3) uint8, before and after.
        led_colour_fraction: The LED's green and blue rise per unit of its red rise.
        margin_counts: Residual margin [8-bit counts] a neighbour must win by.
        min_rise_counts: Pixels whose larger red rise is at most this [8-bit counts] are left
            as they are (no choice lifts them to the near field; the threshold in counts).
    """

    on_rgb: NDArray[np.uint8]
    offs_rgb: Sequence[NDArray[np.uint8]]
    led_colour_fraction: float
    margin_counts: float
    min_rise_counts: float


def raw_score(
    on: NDArray[np.uint8],
    offs: Sequence[NDArray[np.uint8]],
    gain_counts: float,
    tolerance_counts: float = 3.0,
    select: ColourSelect | None = None,
) -> NDArray[np.float32]:
    """Unsmoothed score image (H, W) float32: how much redder the on frame is than its off
    neighbours, over ``gain_counts`` (module doc: the mean of the two differences where the
    off frames agree within ``tolerance_counts``, their minimum where the scene moved, or with
    ``select`` the difference to the neighbour that shows the same surface). Inputs are (H, W)
    uint8 red channels; one neighbour gives its plain difference."""
    scale = 1.0 / gain_counts
    if len(offs) == 1:
        return np.asarray(cv2.subtract(on, offs[0], dtype=cv2.CV_32F), dtype=np.float32) * np.float32(scale)
    before, after = offs[0], offs[1]
    scratch = cv2.max(before, after)
    smaller = cv2.subtract(on, scratch, dtype=cv2.CV_16S)  # min(d_b, d_a)
    # In doubled counts (uint8, saturating): 2x = |after - before|, 2 tent(x) = min(2x, 4 tau - 2x)+.
    two_x = cv2.absdiff(before, after, dst=scratch)
    four_tau = min(255, round(4.0 * tolerance_counts))
    moving = np.asarray(two_x) > four_tau if select is not None else None
    two_tent = cv2.min(two_x, cv2.subtract(np.full_like(two_x, four_tau), two_x), dst=two_x)
    raw = np.asarray(cv2.addWeighted(smaller, scale, two_tent, 0.5 * scale, 0.0, dtype=cv2.CV_32F), dtype=np.float32)
    if moving is not None and select is not None:
        _select_by_colour(raw, moving, on, (before, after), scale, select)
    return raw


def _select_by_colour(
    raw: NDArray[np.float32],
    moving: NDArray[np.bool_],
    on: NDArray[np.uint8],
    offs: tuple[NDArray[np.uint8], NDArray[np.uint8]],
    scale: float,
    select: ColourSelect,
) -> None:
    """Overwrite ``raw`` in the ``moving`` pixels where one off frame predicts the on frame's
    green and blue clearly better (module doc); only in the box of the bands (at least 3 x 3
    px) of moving pixels whose larger red rise exceeds ``select.min_rise_counts``."""
    lift = np.asarray(cv2.subtract(on, cv2.min(offs[0], offs[1]))) > select.min_rise_counts
    # The box of the moving bands (an edge that moved), not of isolated noise pixels.
    bands = cv2.morphologyEx((moving & lift).view(np.uint8), cv2.MORPH_OPEN, _BAND_KERNEL)
    x0, y0, w, h = cv2.boundingRect(bands)
    if w == 0 or h == 0:
        return
    box = (slice(y0, y0 + h), slice(x0, x0 + w))
    on_box = np.ascontiguousarray(select.on_rgb[box])
    c = float(select.led_colour_fraction)
    rise, residual = [], []
    for off_rgb in select.offs_rgb:
        red, green, blue = cv2.split(cv2.subtract(on_box, np.ascontiguousarray(off_rgb[box]), dtype=cv2.CV_32F))
        led = red * np.float32(c)  # the LED's share of green and blue for this red rise
        rise.append(red)
        residual.append(cv2.blur(cv2.add(cv2.absdiff(green, led), cv2.absdiff(blue, led)), (3, 3)))
    m = np.float32(select.margin_counts)
    sel = moving[box]
    out = raw[box]
    np.copyto(out, rise[0] * np.float32(scale), where=sel & (residual[0] + m < residual[1]))
    np.copyto(out, rise[1] * np.float32(scale), where=sel & (residual[1] + m < residual[0]))


def smooth_score(raw: NDArray[np.float32], blur_px: int) -> NDArray[np.float32]:
    """The ``blur_px`` box filter of a score image (the image itself for 1)."""
    if blur_px <= 1:
        return raw
    return np.asarray(cv2.blur(raw, (blur_px, blur_px)), dtype=np.float32)


def proximity_score(
    on: NDArray[np.uint8],
    offs: Sequence[NDArray[np.uint8]],
    gain_counts: float,
    blur_px: int = 3,
    tolerance_counts: float = 3.0,
) -> NDArray[np.float32]:
    """Smoothed score image (H, W) float32, the image the threshold applies to:
    :func:`raw_score` through :func:`smooth_score`."""
    return smooth_score(raw_score(on, offs, gain_counts, tolerance_counts), blur_px)
