"""Frames and intrinsics of the scene's MJCF cameras, as the camera mocks render them.

Frames are OpenCV optical frames (x right, y down, z forward; MuJoCo's camera frame turned by π
about x); pixels are OpenCV pixel-centre coordinates; the world frame is the robot base "O".
Intrinsics are MuJoCo's symmetric pinhole (``fy = (h / 2) / tan(fovy / 2)``, ``fx = fy``,
principal point at the image centre, no distortion). Poses are those of the world's current
``qpos``, computed on a private ``MjData``. The skin plane of a camera under the finger's skin
is the optical z of the ``fingertip`` site.

In full (frames, intrinsics): docs/sim.md.
"""

from __future__ import annotations

import math
import weakref
from typing import NamedTuple

import mujoco
import numpy as np
from numpy.typing import NDArray

from pbhw.errors import ConfigError, InvalidArgumentError
from pbhw.samples import CameraIntrinsics, FloatArray
from pbhw.sim.world import SimWorld

R_CAM_OPTICAL: FloatArray = np.diag([1.0, -1.0, -1.0])
"""Rotation of the OpenCV optical frame in the MuJoCo camera frame (x right, y down, z forward
versus x right, y up, looking along -z). It is its own inverse."""

T_CAM_OPTICAL: FloatArray = np.diag([1.0, -1.0, -1.0, 1.0])
"""Homogeneous transform of the optical frame in the MuJoCo camera frame (no translation)."""

SKIN_SITE = "fingertip"
"""Site at the centre of the skin's outer face (defines the skin plane of the LED model)."""


def camera_id(model: mujoco.MjModel, camera: str) -> int:
    """Id of the MJCF camera named ``camera``; ConfigError listing the cameras if absent."""
    cid = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera))
    if cid < 0:
        names = [model.camera(i).name for i in range(model.ncam)]
        raise ConfigError("camera", f"no camera {camera!r} in the scene; cameras: {names}")
    return cid


def intrinsics_from_fovy(fovy_deg: float, width_px: int, height_px: int) -> CameraIntrinsics:
    """Pinhole intrinsics of a MuJoCo perspective camera (see the module docstring).

    Args:
        fovy_deg: Vertical field of view in [deg].
        width_px, height_px: Image size in [px].
    """
    if not 0.0 < fovy_deg < 180.0:
        raise InvalidArgumentError(f"fovy_deg must be in (0, 180), got {fovy_deg}")
    fy_px = (height_px / 2.0) / math.tan(math.radians(fovy_deg) / 2.0)
    K = np.array([[fy_px, 0.0, (width_px - 1) / 2.0], [0.0, fy_px, (height_px - 1) / 2.0], [0.0, 0.0, 1.0]])
    return CameraIntrinsics(width_px=width_px, height_px=height_px, K=K)


def camera_intrinsics(model: mujoco.MjModel, camera: str, width_px: int, height_px: int) -> CameraIntrinsics:
    """Intrinsics of the MJCF camera ``camera`` rendered at ``width_px`` x ``height_px``."""
    cid = camera_id(model, camera)
    if int(model.cam_projection[cid]) != int(mujoco.mjtProjection.mjPROJ_PERSPECTIVE):
        raise ConfigError("camera", f"camera {camera!r} is not a perspective camera")
    return intrinsics_from_fovy(float(model.cam_fovy[cid]), width_px, height_px)


class SceneState(NamedTuple):
    """What a render of the world depends on at one instant: its configuration and which
    lights are on (copies, independent of the world afterwards)."""

    time_s: float
    qpos: FloatArray
    qvel: FloatArray
    mocap_pos: FloatArray
    mocap_quat: FloatArray
    light_active: NDArray[np.uint8]


class KinematicsSnapshot:
    """A private MjData holding the position-dependent quantities of the world's current
    ``qpos`` (MuJoCo leaves ``xpos``/``cam_xpos`` of the previous physics step in the shared
    data after ``mj_step``)."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self.data = mujoco.MjData(model)

    def capture(self, source: mujoco.MjData) -> SceneState:
        """The scene state of ``source`` (and the model's lights) now."""
        return SceneState(
            float(source.time),
            source.qpos.copy(),
            source.qvel.copy(),
            source.mocap_pos.copy(),
            source.mocap_quat.copy(),
            self.model.light_active.copy(),
        )

    def load(self, state: SceneState) -> mujoco.MjData:
        """Set the private data to ``state`` and compute kinematics, cameras, lights and
        tendons (the model's lights are not touched)."""
        m, d = self.model, self.data
        d.time = state.time_s
        d.qpos[:] = state.qpos
        d.qvel[:] = state.qvel
        if m.nmocap:
            d.mocap_pos[:] = state.mocap_pos
            d.mocap_quat[:] = state.mocap_quat
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_camlight(m, d)
        mujoco.mj_tendon(m, d)
        return d

    def update(self, source: mujoco.MjData) -> mujoco.MjData:
        """Copy the state of ``source`` and compute kinematics, cameras, lights and tendons."""
        return self.load(self.capture(source))


def _T_world_optical_from(data: mujoco.MjData, cid: int) -> FloatArray:
    T_world_cam = np.eye(4)
    T_world_cam[:3, :3] = np.asarray(data.cam_xmat[cid]).reshape(3, 3)
    T_world_cam[:3, 3] = data.cam_xpos[cid]
    return T_world_cam @ T_CAM_OPTICAL


_SNAPSHOTS: weakref.WeakKeyDictionary[mujoco.MjModel, KinematicsSnapshot] = weakref.WeakKeyDictionary()


def T_world_optical(world: SimWorld, camera: str) -> FloatArray:
    """Pose (4, 4) of ``camera``'s OpenCV optical frame in the world (= robot base) frame, at
    the world's current ``qpos`` (the state that a frame captured now shows).

    ``p_world = T @ [p_optical, 1]``; translation in [m]. The shared ``world.data`` is not
    modified.
    """
    cid = camera_id(world.model, camera)
    snapshot = _SNAPSHOTS.get(world.model)
    if snapshot is None:
        snapshot = _SNAPSHOTS[world.model] = KinematicsSnapshot(world.model)
    return _T_world_optical_from(snapshot.update(world.data), cid)


def skin_plane_z_m(model: mujoco.MjModel, camera: str) -> float | None:
    """Optical z [m] of the skin's outer face (the ``fingertip`` site) for a camera on the
    same body, or None when the scene has no such site on that camera's body."""
    site_id = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, SKIN_SITE))
    cid = camera_id(model, camera)
    if site_id < 0 or int(model.site_bodyid[site_id]) != int(model.cam_bodyid[cid]):
        return None
    R_body_cam = np.zeros(9)
    mujoco.mju_quat2Mat(R_body_cam, model.cam_quat[cid])
    z_optical_in_body = -R_body_cam.reshape(3, 3)[:, 2]  # optical z is MuJoCo's -z
    return float(np.dot(model.site_pos[site_id] - model.cam_pos[cid], z_optical_in_body))
