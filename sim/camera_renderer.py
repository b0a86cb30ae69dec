"""Offscreen rendering of one MJCF camera (colour and depth in one pass), as the camera mocks use it.

One GL context, ``MjrContext`` and ``MjvScene`` per camera and image size, offscreen
multisampling, shadows and reflections off; the scene is built from the world's current
``qpos`` on a private ``MjData``. :meth:`CameraRenderer.render` draws the scene once and reads
back colour and, when asked, the depth buffer of that same pass (a second, depth-only pass
would cost another whole render). Cameras mounted on an arm body hide geom group 3 (the
transparent skin they look through) and do not render the finger LED's MuJoCo light: its GL
falloff reaches far beyond 1 cm, and the camera mock models the LED's near-field light itself
(:mod:`pbhw.sim.finger_led_light`). Depth is along the optical axis in [m], 0 where nothing was
hit before the far clipping plane. Transparent geoms (the fingertip skin, in the fixed camera's
view) are not in the depth buffer: a pixel through them has the depth of what lies behind.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator

import mujoco
import numpy as np
from mujoco import gl_context
from numba import njit
from numpy.typing import NDArray

from pbhw.errors import DeviceError
from pbhw.franka_constants import FINGER_LED
from pbhw.sim.camera_geometry import KinematicsSnapshot, SceneState, camera_id
from pbhw.sim.world import SimWorld

SKIN_GEOM_GROUP = 3
"""Geom group of the finger's transparent skin, hidden from cameras mounted on the arm."""
_DEPTH_FAR_FRACTION = 0.999  # depth at or beyond this fraction of zfar is "no return" (0)


@njit(cache=True)
def _depth_from_buffer(
    buffer: NDArray[np.float32], c_coef: float, d_coef: float, invalid_m: float, out: NDArray[np.float32]
) -> None:  # pragma: no cover - compiled
    """Metric depth (row 0 at the top) from the reversed-Z depth buffer (row 0 at the bottom):
    d / (z + c) in float64, as ``mujoco.Renderer`` computes it; 0 at or beyond ``invalid_m``."""
    h, w = buffer.shape
    invalid = np.float32(invalid_m)
    for i in range(h):
        src = h - 1 - i
        for j in range(w):
            z = np.float32(d_coef / (np.float64(buffer[src, j]) + c_coef))
            out[i, j] = 0.0 if z >= invalid else z


_IDLE_GL: dict[tuple[int, int, int], list[gl_context.GLContext]] = {}
"""GL contexts of closed renderers, by thread and framebuffer size, for the next renderer of
that thread (a context stays current in the thread that last made it current, so another
thread cannot take it): a fresh context compiles llvmpipe's shaders again, a reused one does
not (docs/sim.md, "Rendering")."""


def _idle_key(width_px: int, height_px: int) -> tuple[int, int, int]:
    return threading.get_ident(), width_px, height_px


def _gl_context(width_px: int, height_px: int) -> gl_context.GLContext:
    idle = _IDLE_GL.get(_idle_key(width_px, height_px))
    if idle:
        return idle.pop()
    if gl_context.GLContext is None:  # pragma: no cover - a MuJoCo build without GL
        raise DeviceError("this MuJoCo build has no GL context")
    return gl_context.GLContext(width_px, height_px)


@contextlib.contextmanager
def offscreen_settings(model: mujoco.MjModel, width_px: int, height_px: int) -> Iterator[None]:
    """While creating a GL rendering context for ``model``: no multisampling (a sample-blended
    edge would mix segmentation ids and depths) and a framebuffer of at least the image size.
    The context takes both from the model at creation; the model is restored afterwards."""
    quality, glob = model.vis.quality, model.vis.global_
    saved = (int(quality.offsamples), int(glob.offwidth), int(glob.offheight))
    quality.offsamples = 0
    glob.offwidth = max(saved[1], width_px)
    glob.offheight = max(saved[2], height_px)
    try:
        yield
    finally:
        quality.offsamples, glob.offwidth, glob.offheight = saved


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
        self.option = mujoco.MjvOption()
        """The scene option (geom groups shown) every update uses."""
        self.option.geomgroup[:4] = 1
        if self.hides_skin:
            self.option.geomgroup[SKIN_GEOM_GROUP] = 0
        self.mjv_camera = mujoco.MjvCamera()
        self.mjv_camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self.mjv_camera.fixedcamid = self.camera_id
        self._snapshot = KinematicsSnapshot(model)
        self._depth_coefficients(model)
        self._rgb_buffer = np.empty((height_px, width_px, 3), dtype=np.uint8)
        self._depth_buffer = np.empty((height_px, width_px), dtype=np.float32)
        self._rect = mujoco.MjrRect(0, 0, width_px, height_px)
        self._gl: gl_context.GLContext | None = None
        self._context: mujoco.MjrContext | None = None
        self._open_context(model, camera)
        # Room for every geom, site and tendon twice over (mujoco.Renderer's 10,000 is costly to
        # allocate for every rig); a scene that outgrows it is refused, never cut.
        self.scene = mujoco.MjvScene(model, maxgeom=max(1000, 4 * (model.ngeom + model.nsite + model.ntendon)))
        """The scene every render draws (rendering flags: ``scene.flags``)."""
        self.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        self.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0

    def _depth_coefficients(self, model: mujoco.MjModel) -> None:
        """The reversed-Z depth buffer's mapping to metres, in float32 as glFrustum has it."""
        extent = model.stat.extent
        znear = np.float32(model.vis.map.znear * extent)
        zfar = np.float32(model.vis.map.zfar * extent)
        c_coef = -(zfar + znear) / (zfar - znear)
        d_coef = -(np.float32(2) * zfar * znear) / (zfar - znear)
        self._c_coef = float(np.float32(-0.5) * c_coef - np.float32(0.5))
        self._d_coef = float(np.float32(-0.5) * d_coef)
        self._depth_invalid_m = float(np.float32(_DEPTH_FAR_FRACTION * float(zfar)))

    def _open_context(self, model: mujoco.MjModel, camera: str) -> None:
        """The GL context and MjrContext (see :func:`offscreen_settings`)."""
        try:
            with offscreen_settings(model, self.width_px, self.height_px):
                self._gl = _gl_context(self.width_px, self.height_px)
                self._gl.make_current()
                self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
                mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._context)
                self._context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        except Exception as exc:  # mujoco raises FatalError/RuntimeError without a GL backend
            self.close()
            if isinstance(exc, DeviceError):
                raise
            raise DeviceError(
                f"cannot create an offscreen renderer for camera {camera!r} ({exc}); "
                "import pbhw.sim before mujoco so that MUJOCO_GL=egl applies"
            ) from exc

    @property
    def closed(self) -> bool:
        return self._context is None

    def _live(self) -> tuple[gl_context.GLContext, mujoco.MjrContext]:
        if self._gl is None or self._context is None:
            raise DeviceError("the camera renderer is closed")
        return self._gl, self._context

    def update(self, data: mujoco.MjData) -> None:
        """Build the scene from ``data``'s current ``qpos`` (kinematics recomputed privately)."""
        self.update_state(self._snapshot.capture(data))

    def capture_scene(self, data: mujoco.MjData) -> SceneState:
        """What :meth:`update_state` needs to build the scene of ``data`` as it is now."""
        return self._snapshot.capture(data)

    def update_state(self, state: SceneState) -> None:
        """Build the scene of a captured state, with the lights as they were then."""
        self._live()
        snapshot = self._snapshot.load(state)
        lights = self._model.light_active
        now = lights.copy()
        lights[:] = state.light_active
        if self.led_light_id is not None:
            lights[self.led_light_id] = 0
        try:
            mujoco.mjv_updateScene(
                self._model, snapshot, self.option, None, self.mjv_camera, mujoco.mjtCatBit.mjCAT_ALL.value, self.scene
            )
        finally:
            lights[:] = now
        if self.scene.ngeom >= self.scene.maxgeom:
            raise DeviceError(f"the scene needs more than {self.scene.maxgeom} geoms; some would not be drawn")

    def render(self, depth: bool = False) -> tuple[NDArray[np.uint8], NDArray[np.float32] | None]:
        """One pass over the scene of the last :meth:`update`: the colour image (H, W, 3) and,
        if ``depth``, the depth along the optical axis in [m] (H, W) of that same pass, 0 where
        nothing was hit; row 0 at the top, new arrays."""
        gl, context = self._live()
        gl.make_current()
        mujoco.mjr_render(self._rect, self.scene, context)
        mujoco.mjr_readPixels(self._rgb_buffer, self._depth_buffer if depth else None, self._rect, context)
        rgb = np.flipud(self._rgb_buffer).copy()
        if not depth:
            return rgb, None
        depth_m = np.empty_like(self._depth_buffer)
        _depth_from_buffer(self._depth_buffer, self._c_coef, self._d_coef, self._depth_invalid_m, depth_m)
        return rgb, depth_m

    def render_rgb(self) -> NDArray[np.uint8]:
        """Colour image (H, W, 3) of the last :meth:`update`, row 0 at the top."""
        return self.render()[0]

    def render_depth_m(self) -> NDArray[np.float32]:
        """Depth along the optical axis in [m] (H, W) of the last :meth:`update`; 0 where
        nothing was hit before the far clipping plane."""
        depth_m = self.render(depth=True)[1]
        assert depth_m is not None
        return depth_m

    @property
    def snapshot_data(self) -> mujoco.MjData:
        """The private MjData of the last :meth:`update` (its kinematics)."""
        return self._snapshot.data

    def close(self) -> None:
        """Free the MjrContext; the GL context is kept for this process's next renderer of
        the same size. Idempotent."""
        gl, context = getattr(self, "_gl", None), getattr(self, "_context", None)
        self._context = None
        self._gl = None
        if gl is None:
            return
        if context is not None:
            gl.make_current()
            context.free()
            _IDLE_GL.setdefault(_idle_key(self.width_px, self.height_px), []).append(gl)
        else:
            gl.free()  # a context whose MjrContext never came up is not reused

    def __del__(self) -> None:
        # The MjrContext is freed with its GL context current, before the context itself; at
        # interpreter exit EGL may be torn down first (the process's contexts go with it).
        with contextlib.suppress(Exception):
            self.close()
