"""The mock camera's exposure and noise pass against NumPy references and the normal law."""

from __future__ import annotations

import numpy as np
import pytest

from pbhw.sim.image_noise import expose_frame


def test_noise_is_gaussian_with_the_configured_std_and_seeded() -> None:
    flat = np.full((240, 320, 3), 100, np.uint8)
    a = expose_frame(flat, np.random.default_rng(1), noise_std=3.0).astype(float) - 100.0
    b = expose_frame(flat, np.random.default_rng(1), noise_std=3.0).astype(float) - 100.0
    np.testing.assert_array_equal(a, b)
    assert abs(a.mean()) < 0.03 and abs(a.std() - 3.0) < 0.03
    # Rounded normal: P(|n| <= 0.5 sigma-ish bins) against the normal law (Phi(1/6) - Phi(-1/6)).
    assert abs(np.mean(a == 0.0) - 0.1324) < 0.005
    # Channels and neighbours uncorrelated.
    assert abs(np.corrcoef(a[..., 0].ravel(), a[..., 1].ravel())[0, 1]) < 0.01
    assert abs(np.corrcoef(a[:, :-1, 0].ravel(), a[:, 1:, 0].ravel())[0, 1]) < 0.01
    c = expose_frame(flat, np.random.default_rng(2), noise_std=3.0).astype(float) - 100.0
    assert not np.array_equal(a, c)


def test_gain_light_clipping_and_rounding_match_numpy() -> None:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
    light = rng.uniform(0, 300, (24, 32)).astype(np.float32)
    out = expose_frame(rgb, rng, noise_std=0.0, gain=0.5, light=light, green_blue_fraction=0.12)
    ref = rgb.astype(np.float64) * 0.5
    ref[..., 0] += light
    ref[..., 1:] += 0.12 * light[..., None]
    np.testing.assert_array_equal(out, np.floor(np.clip(ref, 0, 255) + 0.5).astype(np.uint8))


def test_bad_frames_are_refused() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="uint8"):
        expose_frame(np.zeros((4, 4, 3), np.float32), rng, noise_std=1.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="does not match"):
        expose_frame(np.zeros((4, 4, 3), np.uint8), rng, noise_std=1.0, light=np.zeros((3, 4), np.float32))
