"""Sensor noise and exposure of a mock camera frame, in one compiled pass.

A rendered RGB frame gets, per pixel and channel: the exposure gain, the finger LED's
near-field light (red, and a fraction of it in green and blue), zero-mean Gaussian read noise,
then clipping to [0, 255] and rounding half up to uint8, all in one loop.

The noise comes from a :class:`PixelNoise` bank: Gaussian values drawn once per camera from its
seeded stream, of which each frame reads a window starting at an offset drawn from the same
stream. Drawing 230,400 normals per 320x240 frame would cost more than the rest of the frame;
one offset costs nothing. Each frame's noise is Gaussian with the camera's standard deviation,
independent across pixels and, at any one pixel, across frames (two frames share a value at a
pixel only if their offsets coincide, about one frame in a million), and it depends only on the
camera's seed and frame count.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

from pbhw.errors import InvalidArgumentError

_SPARE_VALUES = 1 << 20
"""Window offsets a bank offers beyond one frame's values."""


class PixelNoise:
    """Zero-mean Gaussian pixel noise of ``noise_std`` [8-bit counts] for frames of
    ``frame_values`` values (H x W x C), drawn once from ``rng`` (the camera's stream, which
    also draws each frame's offset)."""

    def __init__(self, rng: np.random.Generator, frame_values: int, noise_std: float) -> None:
        if frame_values < 1:
            raise InvalidArgumentError(f"frame_values must be >= 1, got {frame_values}")
        if not (math.isfinite(noise_std) and noise_std >= 0.0):
            raise InvalidArgumentError(f"noise_std must be finite and >= 0, got {noise_std}")
        self.noise_std = float(noise_std)
        self.frame_values = frame_values
        self._rng = rng
        if noise_std > 0.0:
            bank = rng.standard_normal(frame_values + _SPARE_VALUES, dtype=np.float32)
            bank *= np.float32(noise_std)
        else:
            bank = np.zeros(frame_values, dtype=np.float32)
        self.bank: NDArray[np.float32] = bank
        """The drawn values; frame noise is ``bank[offset : offset + frame_values]``."""

    def next_offset(self) -> int:
        """The start of the next frame's window (one draw from the stream; 0 without noise)."""
        if self.noise_std == 0.0:
            return 0
        return int(self._rng.integers(0, self.bank.shape[0] - self.frame_values + 1))


@njit(cache=True)
def _expose(
    rgb: NDArray[np.uint8],
    light: NDArray[np.float32],
    with_light: bool,
    gain: float,
    green_blue_fraction: float,
    bank: NDArray[np.float32],
    offset: int,
) -> NDArray[np.uint8]:  # pragma: no cover - compiled
    h, w, c = rgb.shape
    out = np.empty((h, w, c), dtype=np.uint8)
    n = offset
    for i in range(h):
        for j in range(w):
            extra = float(light[i, j]) if with_light else 0.0
            for k in range(c):
                v = gain * rgb[i, j, k] + bank[n]
                n += 1
                if with_light:
                    v += extra if k == 0 else green_blue_fraction * extra
                v = min(255.0, max(0.0, v))
                out[i, j, k] = math.floor(v + 0.5)
    return out


_NO_LIGHT = np.zeros((1, 1), dtype=np.float32)


def expose_frame(
    rgb: NDArray[np.uint8],
    noise: PixelNoise,
    *,
    gain: float = 1.0,
    light: NDArray[np.float32] | None = None,
    green_blue_fraction: float = 0.0,
) -> NDArray[np.uint8]:
    """``rgb`` (H, W, 3) uint8 with gain, LED light (H, W) in counts, and the next frame of
    ``noise``; a new uint8 array."""
    if rgb.ndim != 3 or rgb.dtype != np.uint8:
        raise InvalidArgumentError(f"expected an (H, W, C) uint8 frame, got {rgb.shape} {rgb.dtype}")
    if rgb.size != noise.frame_values:
        raise InvalidArgumentError(f"the noise bank is for frames of {noise.frame_values} values, got {rgb.shape}")
    if light is not None and light.shape != rgb.shape[:2]:
        raise InvalidArgumentError(f"LED light image {light.shape} does not match the frame {rgb.shape[:2]}")
    lit = light is not None
    return _expose(
        np.ascontiguousarray(rgb),
        np.ascontiguousarray(light, dtype=np.float32) if lit else _NO_LIGHT,
        lit,
        float(gain),
        float(green_blue_fraction),
        noise.bank,
        noise.next_offset(),
    )
