"""The finger LED's near-field light on an arm camera's image, from a depth render.

With ``d`` the distance of each pixel's surface from the skin plane along the optical axis
(clipped at 0), the light is ``led_gain_counts`` at the skin, falling off with e-folding
distance ``led_falloff_m`` and shifted to reach 0 at ``led_range_m`` (nothing beyond it, nor
where nothing was hit). It is the skin's own glow near a surface, not weighted by each
surface's reflectance; the camera mock adds it to the red channel and
``LED_GREEN_BLUE_FRACTION`` of it to green and blue.

In full (the formula, the defaults): docs/sim.md.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit
from numpy.typing import NDArray

LED_GREEN_BLUE_FRACTION = 0.12
"""Fraction of the LED's red light that also reaches the green and blue pixels."""


class LedGlow(NamedTuple):
    """The LED's light on one frame: the frame's depth and the model's parameters.

    Attributes:
        depth_m: Depth along the optical axis in [m] (H, W); 0 where nothing was hit.
        skin_z_m: Optical z of the skin plane in [m].
        gain_counts: Light at the skin plane in [counts] (already scaled by the lit fraction
            of the exposure).
        falloff_m: e-folding distance in [m].
        range_m: No light at or beyond this distance from the skin in [m].
    """

    depth_m: NDArray[np.float32]
    skin_z_m: float
    gain_counts: float
    falloff_m: float
    range_m: float


@njit(cache=True, inline="always")
def glow_counts(
    depth_m: float, skin_z_m: float, gain_counts: float, falloff_m: float, range_m: float
) -> float:  # pragma: no cover - compiled
    """The light [counts] on a pixel whose surface is ``depth_m`` [m] away (module doc)."""
    if depth_m <= 0.0:
        return 0.0
    d = max(depth_m - skin_z_m, 0.0)
    if d >= range_m:
        return 0.0
    tail = math.exp(-range_m / falloff_m)
    return gain_counts * (math.exp(-d / falloff_m) - tail) / (1.0 - tail)


@njit(cache=True)
def _light_image(
    depth_m: NDArray[np.float32], skin_z_m: float, gain_counts: float, falloff_m: float, range_m: float
) -> NDArray[np.float32]:  # pragma: no cover - compiled
    h, w = depth_m.shape
    out = np.empty((h, w), dtype=np.float32)
    for i in range(h):
        for j in range(w):
            out[i, j] = glow_counts(float(depth_m[i, j]), skin_z_m, gain_counts, falloff_m, range_m)
    return out


def led_light_counts(
    depth_m: NDArray[np.float32], skin_z_m: float, gain_counts: float, falloff_m: float, range_m: float
) -> NDArray[np.float32]:
    """The finger LED's light (H, W) in [8-bit counts] on each pixel's surface (module doc;
    the camera mock computes the same per pixel inside its exposure pass).

    Args:
        depth_m: Depth along the optical axis in [m]; 0 where nothing was hit.
        skin_z_m: Optical z of the skin plane in [m].
        gain_counts: Light at the skin plane in [counts].
        falloff_m: e-folding distance in [m].
        range_m: No light at or beyond this distance from the skin in [m].
    """
    return _light_image(np.ascontiguousarray(depth_m, dtype=np.float32), skin_z_m, gain_counts, falloff_m, range_m)
