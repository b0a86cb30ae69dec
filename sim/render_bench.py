"""Render benchmark of the simulated cameras: wall-clock cost per frame on this machine.

Times what a camera mock does per frame (scene update from the current ``qpos``, one render
pass, read-back of colour and, where needed, depth, the LED's light, gain and pixel noise)
against a bare ``mujoco.Renderer`` colour render of the same camera and scene, with the same
settings, in the same run. The world advances one control tick between frames (not timed).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import mujoco
import numpy as np

from pbhw.errors import InvalidArgumentError
from pbhw.franka_constants import FINGER_CAMERA, FINGER_LED, FIXED_CAMERA
from pbhw.rig_config import default_config_path, load_rig_config
from pbhw.sim.camera_renderer import CameraRenderer, offscreen_settings
from pbhw.sim.mock_camera import MockRgbCamera, MockRgbdCamera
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


def _bare_renderer(world: SimWorld, like: CameraRenderer) -> Callable[[], object]:
    """A bare mujoco.Renderer colour render of ``like``'s camera, scene option and flags."""
    with offscreen_settings(world.model, like.width_px, like.height_px):
        renderer = mujoco.Renderer(world.model, like.height_px, like.width_px)
    renderer.scene.flags[:] = like.scene.flags

    def render() -> object:
        renderer.update_scene(world.data, like.mjv_camera, like.option)
        return renderer.render()

    render.close = renderer.close  # type: ignore[attr-defined]
    return render


def render_benchmark(task: str = "open_cap", frames: int = 200) -> dict[str, float]:
    """Median and 99th percentile wall time per frame in [ms] of the sim cameras, and the
    ratio of the medians against a bare ``mujoco.Renderer`` render in the same run.

    Keys, each ``{name}_ms_median`` / ``{name}_ms_p99``: ``finger_frame`` (the finger camera's
    frame, LED dark), ``finger_lit_frame`` (LED lit: depth read back and the LED's light
    added), ``fixed_frame`` (the fixed camera's colour and depth frame), and the baselines
    ``finger_bare_render`` and ``fixed_bare_render``; plus ``finger_frame_to_bare_ratio``,
    ``finger_lit_frame_to_bare_ratio`` and ``fixed_frame_to_bare_ratio``. Image sizes and
    noise are those of the sim rig's config.

    Args:
        task: Task scene to render.
        frames: Frames timed per measurement (>= 1); two warm-up frames are not counted.
    """
    if frames < 1:
        raise InvalidArgumentError(f"frames must be >= 1, got {frames}")
    config = load_rig_config(default_config_path("sim")).replace(task=task)
    world = SimWorld(config)
    finger = MockRgbCamera(world, config.finger_camera, FINGER_CAMERA, "finger_camera")
    fixed = MockRgbdCamera(world, config.fixed_camera, FIXED_CAMERA, "fixed_camera")
    finger.connect()
    fixed.connect()
    # Time a frame's capture and render directly (frames are due at the camera rate).
    world.remove_tick_hook(finger._on_tick)
    world.remove_tick_hook(fixed._on_tick)
    led = int(mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_LIGHT, FINGER_LED))
    assert finger._renderer is not None and fixed._renderer is not None
    bare = {"finger": _bare_renderer(world, finger._renderer), "fixed": _bare_renderer(world, fixed._renderer)}

    def lit(on: bool) -> None:
        world.model.light_active[led] = int(on)  # without a board the LED is the MJCF light's state

    runs: tuple[tuple[str, Callable[[], object]], ...] = (
        ("finger_bare_render", bare["finger"]),
        ("finger_frame", lambda: finger._pixels(finger._capture(world.time_s, 0))),
        ("finger_lit_frame", lambda: finger._pixels(finger._capture(world.time_s, 0))),
        ("fixed_bare_render", bare["fixed"]),
        ("fixed_frame", lambda: fixed._pixels(fixed._capture(world.time_s, 0))),
    )
    try:
        results: dict[str, float] = {}
        for key, run in runs:
            lit(key == "finger_lit_frame")
            _time_ms(run, world, 2)  # warm-up: first-use allocations in the GL driver
            ms = _time_ms(run, world, frames)
            results[f"{key}_ms_median"] = float(np.median(ms))
            results[f"{key}_ms_p99"] = float(np.percentile(ms, 99))
        lit(False)
        for camera, frame_keys in (("finger", ("finger_frame", "finger_lit_frame")), ("fixed", ("fixed_frame",))):
            for key in frame_keys:
                bare_ms = results[f"{camera}_bare_render_ms_median"]
                results[f"{key}_to_bare_ratio"] = results[f"{key}_ms_median"] / bare_ms
        return results
    finally:
        finger.close()
        fixed.close()
        for render in bare.values():
            render.close()  # type: ignore[attr-defined]
