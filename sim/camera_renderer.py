"""Offscreen rendering of one MJCF camera (colour and depth), as the camera mocks use it.

One ``mujoco.Renderer`` (one GL context) per camera and image size, offscreen multisampling,
shadows and reflections off; the scene is built from the world's current ``qpos`` on a private
``MjData``. Cameras mounted on an arm body hide geom group 3 (the transparent skin they look
through) and do not render the finger LED's MuJoCo light: its GL falloff reaches far beyond
1 cm, and the camera mock models the LED's near-field light itself
(:mod:`pbhw.sim.finger_led_light`). Depth is along the optical axis in [m], 0 where nothing was
hit before the far clipping plane.
"""

from __future__ import annotations

import mujoco
import numpy as np
from numpy.typing import NDArray

from pbhw.errors import DeviceError
from pbhw.franka_constants import FINGER_LED
from pbhw.sim.camera_geometry import KinematicsSnapshot, camera_id
from pbhw.sim.world import SimWorld

SKIN_GEOM_GROUP = 3
"""Geom group of the finger's transparent skin, hidden from cameras mounted on the arm."""
_DEPTH_FAR_FRACTION = 0.999  # depth at or beyond this fraction of zfar is "no return" (0)


class CameraRenderer:
    """Offscreen renderer of one MJCF camera at one image size (one GL context).

    Multisampling is forced off for its context and shadows and reflections are off in its
    scene. Cameras mounted on an arm body hide geom group 3 (the skin they look through).

    Args:
        world: The world whose model is rendered.
        camera: MJCF camera name.
        width_px, height_px: Image size in [px].
    """

    def __init__(self, world: SimWorld, camera: str, width_px: int, height_px: int) -> None:
        model = world.model
        self.camera_id = camera_id(model, camera)
        self.width_px = width_px
        self.height_px = height_px
        self.hides_skin = int(model.cam_bodyid[self.camera_id]) in world.arm_body_ids
        led_id = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_LIGHT, FINGER_LED))
        # An arm camera does not render the LED's MuJoCo light (see the module docstring).
        self.led_light_id: int | None = led_id if self.hides_skin and led_id >= 0 else None
        self._model = model
        self._option = mujoco.MjvOption()
        self._option.geomgroup[:4] = 1
        if self.hides_skin:
            self._option.geomgroup[SKIN_GEOM_GROUP] = 0
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = self.camera_id
        self._snapshot = KinematicsSnapshot(model)
        far_m = float(model.vis.map.zfar * model.stat.extent)
        self._depth_invalid_m = np.float32(_DEPTH_FAR_FRACTION * far_m)
        # The GL context takes its framebuffer size and multisampling from the model at
        # creation: set what we need for the creation only.
        quality, glob = model.vis.quality, model.vis.global_
        saved = (int(quality.offsamples), int(glob.offwidth), int(glob.offheight))
        quality.offsamples = 0
        glob.offwidth = max(saved[1], width_px)
        glob.offheight = max(saved[2], height_px)
        try:
            self._renderer: mujoco.Renderer | None = mujoco.Renderer(model, height_px, width_px)
        except Exception as exc:  # mujoco raises FatalError/RuntimeError without a GL backend
            raise DeviceError(
                f"cannot create an offscreen renderer for camera {camera!r} ({exc}); "
                "import pbhw.sim before mujoco so that MUJOCO_GL=egl applies"
            ) from exc
        finally:
            quality.offsamples, glob.offwidth, glob.offheight = saved
        flags = self._renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0

    @property
    def closed(self) -> bool:
        return self._renderer is None

    def _live(self) -> mujoco.Renderer:
        if self._renderer is None:
            raise DeviceError("the camera renderer is closed")
        return self._renderer

    def update(self, data: mujoco.MjData) -> None:
        """Build the scene from ``data``'s current ``qpos`` (kinematics recomputed privately)."""
        renderer = self._live()
        snapshot = self._snapshot.update(data)
        led = self.led_light_id
        if led is None:
            renderer.update_scene(snapshot, self._camera, self._option)
            return
        active = int(self._model.light_active[led])
        self._model.light_active[led] = 0
        try:
            renderer.update_scene(snapshot, self._camera, self._option)
        finally:
            self._model.light_active[led] = active

    def render_rgb(self) -> NDArray[np.uint8]:
        """Colour image (H, W, 3) of the last :meth:`update`, row 0 at the top."""
        return self._live().render()

    def render_depth_m(self) -> NDArray[np.float32]:
        """Depth along the optical axis in [m] (H, W) of the last :meth:`update`; 0 where
        nothing was hit before the far clipping plane."""
        renderer = self._live()
        renderer.enable_depth_rendering()
        try:
            depth = renderer.render()
        finally:
            renderer.disable_depth_rendering()
        depth[depth >= self._depth_invalid_m] = 0.0
        return depth

    def close(self) -> None:
        """Free the GL context. Idempotent."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
