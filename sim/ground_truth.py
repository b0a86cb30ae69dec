"""Ground truth for perception from the simulator: tight boxes of object parts, the projection
of world points into a camera, and the contact point.

Boxes come from a segmentation render: the tight box [px] (pixel-centre convention of
:class:`pbhw.sensing.detection.BoundingBox`) around the pixels of a part's geoms as the camera
sees them; a task's parts (:data:`TASK_PARTS`) are the far plane (the object) and the near
plane (the part the finger acts on). :func:`project_points` maps base-frame points through a
camera's pose and intrinsics to pixels. The contact point is the skin's centre of pressure in
the finger image, ``w = max(0, b - max(gap, 0))``, ``centre = sum(w (u, v)) / sum(w)``, with the
gaps from MuJoCo's ray casts (:class:`ContactTruthProbe`): the definition
:mod:`pbhw.sensing.proximity` estimates. Why not MuJoCo's contact points: docs/sim.md.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import mujoco
import numpy as np
from numpy.typing import NDArray

from pbhw.control.kinematics import ArmKinematics
from pbhw.control.workspace import R_O_EE_DOWN
from pbhw.errors import ConfigError, DeviceError, InvalidArgumentError
from pbhw.franka_constants import Q_READY_RAD
from pbhw.samples import CameraIntrinsics, FloatArray
from pbhw.sensing.detection import BoundingBox
from pbhw.sensing.proximity import DEFAULT_CONTACT_BAND_M
from pbhw.sim.camera_geometry import T_world_optical, camera_intrinsics
from pbhw.sim.camera_renderer import CameraRenderer, offscreen_settings
from pbhw.sim.world import SimWorld

PLANES = ("far", "near")
"""Detection planes: the object seen from afar, and the part the finger acts on."""


@dataclass(frozen=True)
class TaskParts:
    """The geoms (MJCF names) of one task object's far- and near-plane parts."""

    far: tuple[str, ...]
    near: tuple[str, ...]

    def geoms(self, plane: str) -> tuple[str, ...]:
        """Geom names of ``plane`` ("far" or "near")."""
        if plane == "far":
            return self.far
        if plane == "near":
            return self.near
        raise ConfigError("plane", f"unknown plane {plane!r}; valid: {list(PLANES)}")


TASK_PARTS: dict[str, TaskParts] = {
    "open_cap": TaskParts(far=("bottle_body", "bottle_neck"), near=("cap_tab",)),
    "turn_dial": TaskParts(far=("dial_panel",), near=("dial_fin",)),
    "turn_breaker": TaskParts(far=("breaker_housing",), near=("breaker_mark",)),
}


def task_parts(task: str) -> TaskParts:
    """The parts of ``task``; ConfigError for an unknown task."""
    try:
        return TASK_PARTS[task]
    except KeyError:
        raise ConfigError("task", f"unknown task {task!r}; valid tasks: {list(TASK_PARTS)}") from None


def geom_ids(model: mujoco.MjModel, names: Iterable[str]) -> NDArray[np.int32]:
    """Ids of the geoms named ``names``; ConfigError naming a missing one."""
    ids = []
    for name in names:
        gid = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name))
        if gid < 0:
            raise ConfigError("geom", f"no geom {name!r} in model {model.names[:20]!r}...")
        ids.append(gid)
    return np.array(ids, dtype=np.int32)


def box_from_mask(mask: NDArray[np.bool_], min_pixels: int = 1, min_piece_px: int = 1) -> BoundingBox | None:
    """The tight box (score 1) around the True pixels of ``mask`` (H, W).

    Args:
        mask: The part's pixels.
        min_pixels: None when fewer pixels than this remain.
        min_piece_px: 8-connected pieces smaller than this are left out first (a sliver of
            an edge seen through a gap past an occluder: 1 = keep every pixel).
    """
    if min_piece_px > 1 and mask.any():
        _, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
        keep = np.flatnonzero(stats[:, cv2.CC_STAT_AREA] >= min_piece_px)
        keep = keep[keep > 0]
        mask = np.isin(labels, keep)
    count = int(np.count_nonzero(mask))
    if count < max(1, min_pixels):
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    rows = np.flatnonzero(mask.any(axis=1))
    u0, u1, v0, v1 = int(cols[0]), int(cols[-1]), int(rows[0]), int(rows[-1])
    return BoundingBox(
        cx_px=(u0 + u1) / 2.0, cy_px=(v0 + v1) / 2.0, w_px=float(u1 - u0 + 1), h_px=float(v1 - v0 + 1), score=1.0
    )


def part_mask(segmentation: NDArray[np.int32], ids: NDArray[np.int32]) -> NDArray[np.bool_]:
    """Pixels (H, W) of a segmentation render (H, W, 2: object id, object type) that show one
    of the geoms ``ids``."""
    is_geom = segmentation[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
    return is_geom & np.isin(segmentation[..., 0], ids)


class SegmentationRenderer(CameraRenderer):
    """A :class:`~pbhw.sim.camera_renderer.CameraRenderer` (same camera, size, hidden groups and
    kinematics) that also renders segmentation and the ground-truth boxes of a task's parts.

    Args:
        world: The world whose model is rendered.
        camera: MJCF camera name ("finger_cam" or "fixed_cam").
        width_px, height_px: Image size in [px].
        min_pixels: A part covering fewer pixels than this counts as not visible (None).
        min_piece_px: Pieces of a part smaller than this are left out of its box (see
            :func:`box_from_mask`).
    """

    def __init__(
        self, world: SimWorld, camera: str, width_px: int, height_px: int, min_pixels: int = 1, min_piece_px: int = 1
    ) -> None:
        super().__init__(world, camera, width_px, height_px)
        self.world = world
        self.camera = camera
        self.min_pixels = min_pixels
        self.min_piece_px = min_piece_px
        self.intrinsics: CameraIntrinsics = camera_intrinsics(world.model, camera, width_px, height_px)
        parts = task_parts(world.config.task)
        self._part_ids = {plane: geom_ids(world.model, parts.geoms(plane)) for plane in PLANES}
        # Segmentation by mujoco.Renderer (its own context), on the same kinematics and option.
        with offscreen_settings(world.model, width_px, height_px):
            self._segmenter: mujoco.Renderer | None = mujoco.Renderer(world.model, height_px, width_px)
        self._segmenter.enable_segmentation_rendering()

    def update(self, data: mujoco.MjData) -> None:
        super().update(data)
        if self._segmenter is not None:
            self._segmenter.update_scene(self.snapshot_data, self.mjv_camera, self.option)

    def close(self) -> None:
        super().close()
        segmenter = getattr(self, "_segmenter", None)
        if segmenter is not None:
            segmenter.close()
            self._segmenter = None

    def render_segmentation(self) -> NDArray[np.int32]:
        """Segmentation (H, W, 2) of the last :meth:`update`: [..., 0] the object id, [..., 1]
        the ``mjtObj`` type (geom ids where the type is ``mjOBJ_GEOM``), -1 for background."""
        if self._segmenter is None:
            raise DeviceError("the segmentation renderer is closed")
        return self._segmenter.render()

    def boxes(self, segmentation: NDArray[np.int32] | None = None) -> dict[str, BoundingBox | None]:
        """Ground-truth box per plane ("far", "near") of the last :meth:`update` (None where the
        part covers fewer than ``min_pixels``)."""
        seg = self.render_segmentation() if segmentation is None else segmentation
        return {
            plane: box_from_mask(part_mask(seg, ids), self.min_pixels, self.min_piece_px)
            for plane, ids in self._part_ids.items()
        }

    def visible_pixels(self, segmentation: NDArray[np.int32]) -> dict[str, int]:
        """Number of visible pixels of each plane's part in ``segmentation``."""
        return {plane: int(np.count_nonzero(part_mask(segmentation, ids))) for plane, ids in self._part_ids.items()}

    def capture(self, noise_std: float = 0.0, rng: np.random.Generator | None = None) -> GroundTruthView:
        """Render the world's current state: colour (with Gaussian pixel noise of ``noise_std``
        8-bit counts, as the camera mocks add), segmentation, boxes and the contact site."""
        self.update(self.world.data)
        rgb = self.render_rgb()
        if noise_std > 0.0:
            rng = rng if rng is not None else np.random.default_rng(0)
            noisy = rgb.astype(np.float32) + rng.standard_normal(rgb.shape, dtype=np.float32) * np.float32(noise_std)
            rgb = np.clip(noisy + np.float32(0.5), 0.0, 255.0).astype(np.uint8)
        seg = self.render_segmentation()
        return GroundTruthView(
            camera=self.camera,
            rgb=rgb,
            segmentation=seg,
            boxes=self.boxes(seg),
            visible_px=self.visible_pixels(seg),
            contact_px=project_site(self.world, self.world.task.contact_site, self.camera, self.intrinsics),
        )


@dataclass(frozen=True)
class GroundTruthView:
    """One rendered view with its ground truth.

    Attributes:
        camera: MJCF camera name.
        rgb: Colour image (H, W, 3) uint8.
        segmentation: (H, W, 2) int32 (object id, object type), see
            :meth:`SegmentationRenderer.render_segmentation`.
        boxes: Ground-truth box per plane ("far", "near"), None where not visible.
        visible_px: Visible pixels of each plane's part.
        contact_px: The task's contact site projected (u, v) in [px], None when off-image.
    """

    camera: str
    rgb: NDArray[np.uint8]
    segmentation: NDArray[np.int32]
    boxes: dict[str, BoundingBox | None]
    visible_px: dict[str, int]
    contact_px: FloatArray | None


def place_fingertip(
    world: SimWorld, kinematics: ArmKinematics, p_m: FloatArray, object_angle_rad: float = 0.0
) -> FloatArray:
    """Teleport the arm at rest so that the fingertip is at ``p_m`` (base frame, [m]) with the
    finger pointing down (:data:`pbhw.control.workspace.R_O_EE_DOWN`), and the task object's joint at
    ``object_angle_rad``. Returns the joint positions (7,) in [rad]."""
    q = kinematics.inverse_kinematics(np.asarray(p_m, dtype=float), R_O_EE_DOWN, Q_READY_RAD, q_posture=Q_READY_RAD)
    world.reset(q, object_angle_rad)
    return q


def site_position_m(world: SimWorld, site: str) -> FloatArray:
    """World position (3,) in [m] of the MJCF site ``site`` at the world's current ``qpos``."""
    sid = int(mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_SITE, site))
    if sid < 0:
        raise ConfigError("site", f"no site {site!r} in the scene")
    # site_xpos of the shared data may lag qpos after a physics step: recompute privately.
    data = mujoco.MjData(world.model)
    data.qpos[:] = world.data.qpos
    if world.model.nmocap:
        data.mocap_pos[:] = world.data.mocap_pos
        data.mocap_quat[:] = world.data.mocap_quat
    mujoco.mj_kinematics(world.model, data)
    return np.array(data.site_xpos[sid])


def project_points(
    points_world_m: FloatArray, T_world_opt: FloatArray, intrinsics: CameraIntrinsics
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Project world points into a camera.

    Args:
        points_world_m: Points (N, 3) or (3,) in the world (robot base) frame in [m].
        T_world_opt: Pose (4, 4) of the camera's OpenCV optical frame in the world frame.
        intrinsics: The camera's intrinsics (distortion applied when non-zero).

    Returns:
        (pixels (N, 2) as (u, v) in [px], pixel-centre convention; in_front (N,) True where
        the point is in front of the camera (optical z > 0); pixels of points behind it are
        NaN). A point in front may still project outside the image: see :func:`in_image`.
    """
    pts = np.atleast_2d(np.asarray(points_world_m, dtype=float))
    if pts.shape[1] != 3:
        raise InvalidArgumentError(f"points must be (N, 3), got {pts.shape}")
    T_opt_world = np.linalg.inv(np.asarray(T_world_opt, dtype=float))
    p_opt = pts @ T_opt_world[:3, :3].T + T_opt_world[:3, 3]
    in_front = p_opt[:, 2] > 1e-9
    uv = np.full((len(pts), 2), np.nan)
    if np.any(in_front):
        dist = np.asarray(intrinsics.dist, dtype=float)
        front = p_opt[in_front]
        if np.any(dist != 0.0):
            projected, _ = cv2.projectPoints(front.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), intrinsics.K, dist)
            uv[in_front] = projected.reshape(-1, 2)
        else:
            K = intrinsics.K
            uv[in_front, 0] = K[0, 0] * front[:, 0] / front[:, 2] + K[0, 1] * front[:, 1] / front[:, 2] + K[0, 2]
            uv[in_front, 1] = K[1, 1] * front[:, 1] / front[:, 2] + K[1, 2]
    return uv, in_front


def in_image(uv_px: FloatArray, intrinsics: CameraIntrinsics) -> NDArray[np.bool_]:
    """Whether each pixel (N, 2) lies on the image (pixel-centre convention: the image covers
    [-0.5, W - 0.5) x [-0.5, H - 0.5)); NaN counts as outside."""
    uv = np.atleast_2d(uv_px)
    with np.errstate(invalid="ignore"):
        return (
            (uv[:, 0] >= -0.5)
            & (uv[:, 0] < intrinsics.width_px - 0.5)
            & (uv[:, 1] >= -0.5)
            & (uv[:, 1] < intrinsics.height_px - 0.5)
        )


def project_site(world: SimWorld, site: str, camera: str, intrinsics: CameraIntrinsics) -> FloatArray | None:
    """Pixel (u, v) in [px] of the MJCF site ``site`` (e.g. the task's contact site) in
    ``camera`` at the world's current ``qpos``; None when it is behind the camera or off the
    image. The shared ``world.data`` is not modified."""
    uv, front = project_points(site_position_m(world, site), T_world_optical(world, camera), intrinsics)
    if not front[0] or not in_image(uv, intrinsics)[0]:
        return None
    return np.asarray(uv[0])


# -- contact truth --------------------------------------------------------------------------
SKIN_GEOM = "finger_skin"
"""The finger's skin pad (MJCF geom) whose contacts with the scene are the touch."""
SKIN_BAND_M = DEFAULT_CONTACT_BAND_M
"""Conformance depth ``b`` [m] of the skin in the contact-point definition, the estimator's
default (module doc of :mod:`pbhw.sensing.proximity`)."""


@dataclass(frozen=True)
class ContactTruth:
    """The finger camera's near field and the skin's contacts at one instant.

    Attributes:
        gap_m: Height (H, W) [m] of the first surface along each pixel's ray above the skin
            plane (optical z minus the skin's), from MuJoCo's ray casts against the geoms
            (not the renderer); negative where a surface is pressed into the skin, inf where
            nothing is hit.
        nearest_m: Smallest ``gap_m`` (inf when nothing is in view).
        centre_px: The skin's centre of pressure (u, v) [px]: the ``(b - max(gap, 0))+``
            weighted centroid of the pixels, when something lies within ``b`` of the skin
            plane and MuJoCo reports the skin touching; else None.
        band_px: Pixels of the contact band (``gap_m < b``).
        mujoco_px: MuJoCo's skin contact points (N, 2) projected into the image [px].
        mujoco_force_N: Normal force (N,) [N] of each of those contacts (``mj_contactForce``).
        mujoco_geoms: Name of the geom each of those contacts touches.
    """

    gap_m: NDArray[np.float64]
    nearest_m: float
    centre_px: FloatArray | None
    band_px: int
    mujoco_px: FloatArray
    mujoco_force_N: FloatArray
    mujoco_geoms: tuple[str, ...]

    @property
    def touching(self) -> bool:
        """MuJoCo reports at least one contact of the skin."""
        return len(self.mujoco_force_N) > 0

    def mujoco_points_gap_m(self, radius_px: int = 2) -> FloatArray:
        """Per MuJoCo contact point: the smallest ray-cast gap [m] within ``radius_px`` of its
        pixel (inf off the image). Close to 0 (the contact's depth) where the collider and the
        ray casts agree on where the surfaces meet; the neighbourhood covers a point on an
        edge, whose own pixel may show the surface beyond it."""
        h, w = self.gap_m.shape
        out = np.full(len(self.mujoco_px), np.inf)
        for i, (u, v) in enumerate(self.mujoco_px):
            if not (np.isfinite(u) and np.isfinite(v)):
                continue
            iu, iv = round(float(u)), round(float(v))
            u0, u1 = max(iu - radius_px, 0), min(iu + radius_px + 1, w)
            v0, v1 = max(iv - radius_px, 0), min(iv + radius_px + 1, h)
            if u0 < u1 and v0 < v1:
                out[i] = float(self.gap_m[v0:v1, u0:u1].min())
        return out


def skin_centre_of_pressure(gap_m: NDArray[np.float64], band_m: float = SKIN_BAND_M) -> tuple[FloatArray | None, int]:
    """Centre of pressure (u, v) [px] of a skin of conformance depth ``band_m`` over a gap
    field (H, W) [m] (see :class:`ContactTruth`), and the pixels of the band; None when
    nothing lies within ``band_m`` of the skin plane."""
    weight = band_m - np.maximum(gap_m, 0.0)
    band = weight > 0.0
    count = int(np.count_nonzero(band))
    if count == 0:
        return None, 0
    rows, cols = np.nonzero(band)
    w = weight[rows, cols]
    return np.array([float(cols @ w), float(rows @ w)]) / float(w.sum()), count


class ContactTruthProbe:
    """Ground truth of the finger camera's near field: the surface height over the skin plane
    per pixel by MuJoCo ray casts (``mj_multiRay``: the collider's own geometry, independent of
    the renderer that the LED light is drawn from), the skin's centre of pressure, and MuJoCo's
    skin contacts with their normal forces.

    Rays go through every ``stride_px``-th pixel first; where one of them finds a surface
    within ``band_m + guard_m`` of the skin, every pixel of the box around those samples
    (widened by ``stride_px``) is cast. Elsewhere ``gap_m`` holds the samples and inf between
    them: a band narrower than the stride standing more than ``guard_m`` above everything
    around it (a thin post pointing at the skin) would be missed; the task objects have none.

    Args:
        world: The world (its current ``qpos``; the shared data is not modified).
        camera: The arm camera under the skin.
        intrinsics: That camera's intrinsics (no distortion: MuJoCo renders a pinhole).
        band_m: Skin conformance depth [m] of the centre of pressure.
        cutoff_m: Geoms farther than this [m] from the camera are not cast against.
        stride_px: Spacing [px] of the first, sparse pass.
        guard_m: Margin [m] over ``band_m`` for refining around a sample.
    """

    def __init__(
        self,
        world: SimWorld,
        camera: str,
        intrinsics: CameraIntrinsics,
        band_m: float = SKIN_BAND_M,
        cutoff_m: float = 0.2,
        stride_px: int = 4,
        guard_m: float = 0.002,
    ) -> None:
        from pbhw.sim.camera_geometry import camera_id, skin_plane_z_m

        model = world.model
        self.world = world
        self.camera = camera
        self.intrinsics = intrinsics
        self.band_m = band_m
        self.cutoff_m = cutoff_m
        self.stride_px = max(1, int(stride_px))
        self.guard_m = guard_m
        skin_z = skin_plane_z_m(model, camera)
        if skin_z is None:
            raise ConfigError("camera", f"camera {camera!r} is not under the finger's skin")
        self.skin_z_m = skin_z
        self._body = int(model.cam_bodyid[camera_id(model, camera)])
        self._skin = int(geom_ids(model, [SKIN_GEOM])[0])
        K, w, h = intrinsics.K, intrinsics.width_px, intrinsics.height_px
        u, v = np.meshgrid(np.arange(w), np.arange(h))
        rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.shape)], axis=-1)
        self._rays_opt = rays.reshape(-1, 3)  # optical z = 1: a hit at ray parameter t has z = t
        s = self.stride_px
        self._sparse = (np.arange(s // 2, h, s)[:, None] * w + np.arange(s // 2, w, s)[None, :]).ravel()
        self._groups = np.array([1, 1, 1, 0, 1, 1], dtype=np.uint8)  # not the skin's group 3
        self._data = mujoco.MjData(model)

    def _cast(self, R_world_opt: FloatArray, origin: FloatArray, pixels: NDArray[np.intp]) -> FloatArray:
        """Optical z [m] of the first surface along the rays of the flat pixel indices
        ``pixels`` (inf where none within reach)."""
        r = self._rays_opt[pixels]
        # Row-wise rotation without BLAS (its threads stall on a busy machine).
        vec = r[:, 0:1] * R_world_opt[:, 0] + r[:, 1:2] * R_world_opt[:, 1] + r[:, 2:3] * R_world_opt[:, 2]
        n = len(pixels)
        geomid = np.zeros(n, dtype=np.int32)
        dist = np.zeros(n, dtype=np.float64)
        mujoco.mj_multiRay(
            self.world.model, self._data, origin, np.ascontiguousarray(vec).reshape(-1), self._groups, 1,
            self._body, geomid, dist, None, n, self.cutoff_m,
        )  # fmt: skip
        return np.where(dist >= 0.0, dist, np.inf)

    def capture(self) -> ContactTruth:
        """The truth at the world's current state."""
        m, src, d = self.world.model, self.world.data, self._data
        d.qpos[:] = src.qpos
        if m.nmocap:
            d.mocap_pos[:] = src.mocap_pos
            d.mocap_quat[:] = src.mocap_quat
        mujoco.mj_kinematics(m, d)
        T = T_world_optical(self.world, self.camera)
        R, origin = T[:3, :3], T[:3, 3].copy()
        h, w, s = self.intrinsics.height_px, self.intrinsics.width_px, self.stride_px
        gap = np.full(h * w, np.inf)
        gap[self._sparse] = self._cast(R, origin, self._sparse) - self.skin_z_m
        near = self._sparse[gap[self._sparse] < self.band_m + self.guard_m]
        if len(near):
            rows, cols = near // w, near % w
            v0, v1 = max(int(rows.min()) - s, 0), min(int(rows.max()) + s + 1, h)
            u0, u1 = max(int(cols.min()) - s, 0), min(int(cols.max()) + s + 1, w)
            box = (np.arange(v0, v1)[:, None] * w + np.arange(u0, u1)[None, :]).ravel()
            gap[box] = self._cast(R, origin, box) - self.skin_z_m
        gap_m = gap.reshape(h, w)
        uv, force, names = self._mujoco_contacts(T)
        centre, band = skin_centre_of_pressure(gap_m, self.band_m)
        return ContactTruth(
            gap_m=gap_m,
            nearest_m=float(gap.min()),
            centre_px=centre if len(force) else None,
            band_px=band,
            mujoco_px=uv,
            mujoco_force_N=force,
            mujoco_geoms=names,
        )

    def _mujoco_contacts(self, T_world_opt: FloatArray) -> tuple[FloatArray, FloatArray, tuple[str, ...]]:
        """MuJoCo's contacts of the skin in the shared data (the last physics step)."""
        m, d = self.world.model, self.world.data
        points, forces, names = [], [], []
        wrench = np.zeros(6)
        for i in range(d.ncon):
            c = d.contact[i]
            if self._skin not in (c.geom1, c.geom2) or c.exclude != 0:
                continue
            mujoco.mj_contactForce(m, d, i, wrench)
            points.append(np.array(c.pos))
            forces.append(float(wrench[0]))
            other = c.geom2 if c.geom1 == self._skin else c.geom1
            names.append(m.geom(other).name)
        if not points:
            return np.zeros((0, 2)), np.zeros(0), ()
        uv, _ = project_points(np.array(points), T_world_opt, self.intrinsics)
        return uv, np.array(forces), tuple(names)
