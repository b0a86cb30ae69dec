"""The mock camera's exposure and noise pass against NumPy references and the normal law."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from pbhw.sim.finger_led_light import LedGlow, led_light_counts
from pbhw.sim.image_noise import PixelNoise, expose_frame

_SHAPE = (240, 320, 3)


def _noise(seed: int, std: float = 3.0) -> PixelNoise:
    return PixelNoise(np.random.default_rng(seed), math.prod(_SHAPE), std)


def test_noise_is_gaussian_with_the_configured_std_and_seeded() -> None:
    flat = np.full(_SHAPE, 100, np.uint8)
    a = expose_frame(flat, _noise(1)).astype(float) - 100.0
    b = expose_frame(flat, _noise(1)).astype(float) - 100.0
    np.testing.assert_array_equal(a, b)
    assert abs(a.mean()) < 0.03 and abs(a.std() - math.sqrt(3.0**2 + 1 / 12)) < 0.03
    # Rounded normal: P(|n| < 0.5) against the normal law (Phi(1/6) - Phi(-1/6)).
    assert abs(np.mean(a == 0.0) - 0.1324) < 0.005
    # Channels and neighbours uncorrelated.
    assert abs(np.corrcoef(a[..., 0].ravel(), a[..., 1].ravel())[0, 1]) < 0.01
    assert abs(np.corrcoef(a[:, :-1, 0].ravel(), a[:, 1:, 0].ravel())[0, 1]) < 0.01
    c = expose_frame(flat, _noise(2)).astype(float) - 100.0
    assert not np.array_equal(a, c)


def test_consecutive_frames_have_independent_noise_at_each_pixel() -> None:
    flat = np.full(_SHAPE, 100, np.uint8)
    noise = _noise(3)
    frames = [expose_frame(flat, noise).astype(float).ravel() - 100.0 for _ in range(6)]
    for first, second in itertools.pairwise(frames):
        assert abs(np.corrcoef(first, second)[0, 1]) < 0.01
        assert abs(second.std() - math.sqrt(3.0**2 + 1 / 12)) < 0.03
    # The temporal mean of a pixel converges as for independent draws (std / sqrt(n)).
    mean = np.mean(frames, axis=0)
    assert abs(mean.std() - math.sqrt((9.0 + 1 / 12) / 6)) < 0.05


def test_gain_led_light_clipping_and_rounding_match_numpy() -> None:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
    depth = rng.uniform(0.0, 0.03, (24, 32)).astype(np.float32)
    depth[::5, ::3] = 0.0  # no return
    glow = LedGlow(depth, 0.01, 300.0, 0.0035, 0.015)
    out = expose_frame(rgb, PixelNoise(rng, rgb.size, 0.0), gain=0.5, glow=glow, green_blue_fraction=0.12)
    light = 0.5 * led_light_counts(depth, 0.01, 300.0, 0.0035, 0.015).astype(np.float64)
    assert light.max() > 100.0 and 0.1 < (light == 0.0).mean() < 0.9  # both lit and unlit pixels
    ref = rgb.astype(np.float64) * 0.5
    ref[..., 0] += light
    ref[..., 1:] += 0.12 * light[..., None]
    np.testing.assert_array_equal(out, np.floor(np.clip(ref, 0, 255) + 0.5).astype(np.uint8))


def test_bad_frames_and_banks_are_refused() -> None:
    rng = np.random.default_rng(0)
    noise = PixelNoise(rng, 48, 1.0)
    with pytest.raises(ValueError, match="uint8"):
        expose_frame(np.zeros((4, 4, 3), np.float32), noise)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="does not match"):
        expose_frame(np.zeros((4, 4, 3), np.uint8), noise, glow=LedGlow(np.zeros((3, 4), np.float32), 0.01, 1, 1, 1))
    with pytest.raises(ValueError, match="frames of 48 values"):
        expose_frame(np.zeros((5, 4, 3), np.uint8), noise)
    with pytest.raises(ValueError, match="noise_std"):
        PixelNoise(rng, 48, float("nan"))
