"""Sensor noise and exposure of a mock camera frame, in one compiled pass.

A rendered 320x240 RGB frame gets, per pixel and channel: the exposure gain, the finger LED's
near-field light (red, and a fraction of it in green and blue), zero-mean Gaussian read noise,
then clipping to [0, 255] and rounding half up to uint8. In NumPy this is eight full-frame
passes and a float32 normal draw of 230,400 values (~4 ms a frame on this machine, more than
the render); here it is one loop.

The Gaussian draws are by inverse CDF from 16-bit uniform integers (``Generator.bytes``, far
cheaper than ``standard_normal``): the normal quantile at the centre of each of the 65,536
equal-probability bins, so the noise is Gaussian to within the bins' width and truncated at
±4.3 σ (the 1-in-65,536 tail). Each frame draws its bytes from the camera's own seeded stream,
so a frame's noise depends only on that camera's seed and frame count.
"""

from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np
from numba import njit
from numpy.typing import NDArray

from pbhw.errors import InvalidArgumentError

_QUANTILES = np.array([NormalDist().inv_cdf((i + 0.5) / 65536.0) for i in range(65536)], dtype=np.float32)
"""Standard-normal quantiles at the centres of 65,536 equal-probability bins."""


@njit(cache=True)
def _expose(
    rgb: NDArray[np.uint8],
    light: NDArray[np.float32],
    with_light: bool,
    noise_std: float,
    gain: float,
    green_blue_fraction: float,
    bits: NDArray[np.uint16],
    quantiles: NDArray[np.float32],
) -> NDArray[np.uint8]:  # pragma: no cover - compiled
    h, w, c = rgb.shape
    out = np.empty((h, w, c), dtype=np.uint8)
    for i in range(h):
        for j in range(w):
            extra = float(light[i, j]) if with_light else 0.0
            for k in range(c):
                v = gain * rgb[i, j, k]
                if with_light:
                    v += extra if k == 0 else green_blue_fraction * extra
                if noise_std > 0.0:
                    v += noise_std * quantiles[bits[(i * w + j) * c + k]]
                v = min(255.0, max(0.0, v))
                out[i, j, k] = math.floor(v + 0.5)
    return out


_NO_LIGHT = np.zeros((1, 1), dtype=np.float32)
_NO_BITS = np.zeros(1, dtype=np.uint16)


def expose_frame(
    rgb: NDArray[np.uint8],
    rng: np.random.Generator,
    *,
    noise_std: float,
    gain: float = 1.0,
    light: NDArray[np.float32] | None = None,
    green_blue_fraction: float = 0.0,
) -> NDArray[np.uint8]:
    """``rgb`` (H, W, 3) uint8 with gain, LED light (H, W) in counts, and Gaussian noise of
    ``noise_std`` counts; a new uint8 array. ``rng`` is the camera's own stream (one draw)."""
    if rgb.ndim != 3 or rgb.dtype != np.uint8:
        raise InvalidArgumentError(f"expected an (H, W, C) uint8 frame, got {rgb.shape} {rgb.dtype}")
    if light is not None and light.shape != rgb.shape[:2]:
        raise InvalidArgumentError(f"LED light image {light.shape} does not match the frame {rgb.shape[:2]}")
    lit = light is not None
    bits = np.frombuffer(rng.bytes(2 * rgb.size), dtype=np.uint16) if noise_std > 0.0 else _NO_BITS
    return _expose(
        np.ascontiguousarray(rgb),
        np.ascontiguousarray(light, dtype=np.float32) if lit else _NO_LIGHT,
        lit,
        float(noise_std),
        float(gain),
        float(green_blue_fraction),
        bits,
        _QUANTILES,
    )
