"""Sensor noise and exposure of a mock camera frame, in one compiled pass.

A rendered RGB frame gets, per pixel and channel: the exposure gain, the finger LED's
near-field light from the frame's depth (red, and a fraction of it in green and blue;
:mod:`pbhw.sim.finger_led_light`), zero-mean Gaussian read noise, then clipping to [0, 255]
and rounding half up to uint8, all in one loop.

The noise comes from a :class:`PixelNoise` bank: Gaussian values drawn once per process and
frame size from a fixed seed, of which each frame reads a window starting at an offset drawn
from the camera's own seeded stream. Drawing 230,400 normals per 320x240 frame would cost more
than the rest of the frame; one offset costs nothing. Each frame's noise is Gaussian with the
camera's standard deviation, independent across pixels and, at any one pixel, across frames
(two frames share a value at a pixel only if their offsets coincide, about one frame in a
million), and it depends only on the camera's seed and frame count.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

from pbhw.errors import InvalidArgumentError
from pbhw.sim.finger_led_light import LedGlow, glow_counts

_SPARE_VALUES = 1 << 20
"""Window offsets a bank offers beyond one frame's values."""


_BANK_SEED = 20261222
_BANKS: dict[tuple[int, float], NDArray[np.float32]] = {}
"""Noise banks by frame size and standard deviation, drawn on first use (the same in every
process: the seed is fixed)."""


def _bank(frame_values: int, noise_std: float) -> NDArray[np.float32]:
    bank = _BANKS.get((frame_values, noise_std))
    if bank is None:
        rng = np.random.default_rng(np.random.SeedSequence([_BANK_SEED, frame_values]))
        bank = rng.standard_normal(frame_values + _SPARE_VALUES, dtype=np.float32)
        bank *= np.float32(noise_std)
        bank.flags.writeable = False
        _BANKS[(frame_values, noise_std)] = bank
    return bank


class PixelNoise:
    """Zero-mean Gaussian pixel noise of ``noise_std`` [8-bit counts] for frames of
    ``frame_values`` values (H x W x C): windows of a bank of this frame size at offsets drawn
    from ``rng`` (the camera's stream)."""

    def __init__(self, rng: np.random.Generator, frame_values: int, noise_std: float) -> None:
        if frame_values < 1:
            raise InvalidArgumentError(f"frame_values must be >= 1, got {frame_values}")
        if not (math.isfinite(noise_std) and noise_std >= 0.0):
            raise InvalidArgumentError(f"noise_std must be finite and >= 0, got {noise_std}")
        self.noise_std = float(noise_std)
        self.frame_values = frame_values
        self._rng = rng
        self.bank: NDArray[np.float32] = (
            _bank(frame_values, self.noise_std) if noise_std > 0.0 else np.zeros(frame_values, dtype=np.float32)
        )
        """The noise values [counts]; frame noise is ``bank[offset : offset + frame_values]``."""

    def next_offset(self) -> int:
        """The start of the next frame's window (one draw from the stream; 0 without noise)."""
        if self.noise_std == 0.0:
            return 0
        return int(self._rng.integers(0, self.bank.shape[0] - self.frame_values + 1))


@njit(cache=True)
def _expose(
    rgb: NDArray[np.uint8],
    depth_m: NDArray[np.float32],
    lit: bool,
    skin_z_m: float,
    led_counts: float,
    falloff_m: float,
    range_m: float,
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
            extra = 0.0
            if lit:
                light = np.float32(glow_counts(float(depth_m[i, j]), skin_z_m, led_counts, falloff_m, range_m))
                extra = gain * float(light)  # the LED's light scales with the exposure too
            for k in range(c):
                v = gain * rgb[i, j, k] + bank[n]
                n += 1
                if lit:
                    v += extra if k == 0 else green_blue_fraction * extra
                v = min(255.0, max(0.0, v))
                out[i, j, k] = math.floor(v + 0.5)
    return out


_NO_DEPTH = np.zeros((1, 1), dtype=np.float32)


def expose_frame(
    rgb: NDArray[np.uint8],
    noise: PixelNoise,
    *,
    gain: float = 1.0,
    glow: LedGlow | None = None,
    green_blue_fraction: float = 0.0,
    offset: int | None = None,
) -> NDArray[np.uint8]:
    """``rgb`` (H, W, 3) uint8 with gain, the LED's light (``glow``: red, and
    ``green_blue_fraction`` of it in green and blue, scaled by ``gain`` as the image is) and the
    noise window of ``noise`` at ``offset`` (None: the next, :meth:`PixelNoise.next_offset`);
    a new uint8 array."""
    if rgb.ndim != 3 or rgb.dtype != np.uint8:
        raise InvalidArgumentError(f"expected an (H, W, C) uint8 frame, got {rgb.shape} {rgb.dtype}")
    if rgb.size != noise.frame_values:
        raise InvalidArgumentError(f"the noise bank is for frames of {noise.frame_values} values, got {rgb.shape}")
    if glow is not None and glow.depth_m.shape != rgb.shape[:2]:
        raise InvalidArgumentError(f"LED depth image {glow.depth_m.shape} does not match the frame {rgb.shape[:2]}")
    lit = glow is not None
    return _expose(
        np.ascontiguousarray(rgb),
        np.ascontiguousarray(glow.depth_m, dtype=np.float32) if glow is not None else _NO_DEPTH,
        lit,
        float(glow.skin_z_m) if glow is not None else 0.0,
        float(glow.gain_counts) if glow is not None else 0.0,
        float(glow.falloff_m) if glow is not None else 1.0,
        float(glow.range_m) if glow is not None else 0.0,
        float(gain),
        float(green_blue_fraction),
        noise.bank,
        noise.next_offset() if offset is None else offset,
    )
