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

import numpy as np
from numpy.typing import NDArray

LED_GREEN_BLUE_FRACTION = 0.12
"""Fraction of the LED's red light that also reaches the green and blue pixels."""


def led_light_counts(
    depth_m: NDArray[np.float32], skin_z_m: float, gain_counts: float, falloff_m: float, range_m: float
) -> NDArray[np.float32]:
    """The finger LED's light (H, W) in [8-bit counts] on each pixel's surface (module doc).

    Args:
        depth_m: Depth along the optical axis in [m]; 0 where nothing was hit.
        skin_z_m: Optical z of the skin plane in [m].
        gain_counts: Light at the skin plane in [counts].
        falloff_m: e-folding distance in [m].
        range_m: No light at or beyond this distance from the skin in [m].
    """
    d = depth_m - np.float32(skin_z_m)
    np.maximum(d, np.float32(0.0), out=d)
    tail = math.exp(-range_m / falloff_m)
    light = np.exp(d * np.float32(-1.0 / falloff_m))
    light -= np.float32(tail)
    light *= np.float32(gain_counts / (1.0 - tail))
    light[(d >= np.float32(range_m)) | (depth_m <= 0.0)] = 0.0
    return light
