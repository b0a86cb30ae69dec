"""Render benchmark of the simulated cameras: wall-clock cost per frame on this machine.

Times the same :class:`~pbhw.sim.camera_renderer.CameraRenderer` path the camera mocks use (scene
update from the current ``qpos`` + render + read-back), the world advancing one control tick
between frames (not timed), plus the mocks' Gaussian pixel noise.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from pbhw.errors import InvalidArgumentError
from pbhw.franka_constants import FINGER_CAMERA, FIXED_CAMERA
from pbhw.rig_config import default_config_path, load_rig_config
from pbhw.sim.camera_renderer import CameraRenderer
from pbhw.sim.world import SimWorld


def _time_ms(run: Callable[[], object], world: SimWorld, frames: int) -> np.ndarray:
    """Wall time in [ms] of ``frames`` calls of ``run``, one world tick before each."""
    out = np.empty(frames)
    for i in range(frames):
        world.step()
        t0 = time.perf_counter()
        run()
        out[i] = (time.perf_counter() - t0) * 1e3
    return out


def render_benchmark(
    task: str = "open_cap", frames: int = 200, width_px: int = 320, height_px: int = 240
) -> dict[str, float]:
    """Median and 99th percentile render time per frame in [ms] of the sim cameras.

    Keys: ``finger_rgb_ms_{median,p99}`` (finger camera, colour), ``fixed_rgb_ms_{...}``
    (fixed camera, colour), ``fixed_depth_ms_{...}`` (fixed camera, depth alone, converted
    to metres); each includes the scene update. Also ``pixel_noise_ms_{...}`` (the
    mocks' Gaussian noise on one colour image).

    Args:
        task: Task scene to render.
        frames: Frames timed per measurement (>= 1); two warm-up frames are not counted.
        width_px, height_px: Image size in [px].
    """
    if frames < 1:
        raise InvalidArgumentError(f"frames must be >= 1, got {frames}")
    config = load_rig_config(default_config_path("sim")).replace(task=task)
    world = SimWorld(config)
    finger = CameraRenderer(world, FINGER_CAMERA, width_px, height_px)
    fixed = CameraRenderer(world, FIXED_CAMERA, width_px, height_px)
    rng = np.random.default_rng(0)
    image = np.zeros((height_px, width_px, 3), dtype=np.uint8)
    std = np.float32(config.finger_camera.noise_std)

    def finger_rgb() -> None:
        finger.update(world.data)
        finger.render_rgb()

    def fixed_rgb() -> None:
        fixed.update(world.data)
        fixed.render_rgb()

    def fixed_depth() -> None:
        fixed.update(world.data)
        fixed.render_depth_m()

    def noise() -> None:
        noisy = rng.standard_normal(image.shape, dtype=np.float32)
        noisy *= std
        noisy += image
        np.clip(noisy, 0.0, 255.0, out=noisy)
        (noisy + np.float32(0.5)).astype(np.uint8)

    try:
        results: dict[str, float] = {}
        for key, run in (
            ("finger_rgb", finger_rgb),
            ("fixed_rgb", fixed_rgb),
            ("fixed_depth", fixed_depth),
            ("pixel_noise", noise),
        ):
            _time_ms(run, world, 2)  # warm-up: first-use allocations in the GL driver
            ms = _time_ms(run, world, frames)
            results[f"{key}_ms_median"] = float(np.median(ms))
            results[f"{key}_ms_p99"] = float(np.percentile(ms, 99))
        return results
    finally:
        finger.close()
        fixed.close()
