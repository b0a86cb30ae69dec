"""Ground truth from the simulator: segmentation boxes and point projection, checked against
each other and against OpenCV."""

from __future__ import annotations

from collections.abc import Iterator

import cv2
import mujoco
import numpy as np
import pytest

from pbhw.control.kinematics import ArmKinematics
from pbhw.errors import ConfigError
from pbhw.rig_config import default_config_path, load_rig_config
from pbhw.samples import CameraIntrinsics
from pbhw.sim.camera_geometry import T_world_optical, camera_intrinsics
from pbhw.sim.ground_truth import (
    TASK_PARTS,
    SegmentationRenderer,
    box_from_mask,
    in_image,
    place_fingertip,
    project_points,
    project_site,
    site_position_m,
    task_parts,
)
from pbhw.sim.world import SimWorld
from pbhw.tasks import TASKS


@pytest.fixture(scope="module")
def worlds() -> Iterator[dict[str, SimWorld]]:
    base = load_rig_config(default_config_path("sim"))
    yield {task: SimWorld(base.replace(task=task)) for task in TASKS}


def test_box_from_mask_convention() -> None:
    mask = np.zeros((20, 30), bool)
    assert box_from_mask(mask) is None
    mask[5:8, 10:14] = True  # rows 5..7, cols 10..13
    box = box_from_mask(mask)
    assert box is not None
    assert (box.cx_px, box.cy_px, box.w_px, box.h_px) == (11.5, 6.0, 4.0, 3.0)
    mask[15, 25] = True  # a one-pixel sliver
    assert box_from_mask(mask).w_px == 16.0  # type: ignore[union-attr]
    assert box_from_mask(mask, min_piece_px=2) == box
    assert box_from_mask(mask, min_pixels=50) is None


def test_projection_matches_opencv() -> None:
    K = np.array([[300.0, 0.0, 159.5], [0.0, 300.0, 119.5], [0.0, 0.0, 1.0]])
    dist = np.array([0.1, -0.05, 0.001, 0.002, 0.0])
    rng = np.random.default_rng(0)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.3, -0.2, 0.1]))[0]
    T[:3, 3] = [0.2, -0.1, 0.5]
    pts_opt = np.column_stack([rng.uniform(-0.2, 0.2, (20, 2)), rng.uniform(0.3, 1.0, 20)])
    pts_world = pts_opt @ T[:3, :3].T + T[:3, 3]
    for d in (np.zeros(5), dist):
        intr = CameraIntrinsics(320, 240, K, d)
        uv, front = project_points(pts_world, T, intr)
        ref, _ = cv2.projectPoints(pts_opt.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, d)
        assert front.all()
        np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-9)
    behind = T[:3, :3] @ np.array([0.0, 0.0, -1.0]) + T[:3, 3]
    uv, front = project_points(behind, T, CameraIntrinsics(320, 240, K))
    assert not front[0] and np.isnan(uv).all()
    assert not in_image(uv, CameraIntrinsics(320, 240, K))[0]
    assert in_image(np.array([[-0.5, -0.5], [319.49, 239.49]]), CameraIntrinsics(320, 240, K)).all()


@pytest.mark.parametrize("camera", ["finger_cam", "fixed_cam"])
@pytest.mark.parametrize("task", TASKS)
def test_target_site_projects_into_far_box(
    worlds: dict[str, SimWorld], kinematics: ArmKinematics, task: str, camera: str
) -> None:
    """The far-plane site (object centre) projects inside the far box of the segmentation, and
    the contact site projects next to the near part (it sits on its surface)."""
    world = worlds[task]
    contact = site_position_m(world, world.task.contact_site)
    place_fingertip(world, kinematics, contact + np.array([0.0, 0.0, 0.12]))
    r = SegmentationRenderer(world, camera, 320, 240)
    try:
        view = r.capture()
    finally:
        r.close()
    far = view.boxes["far"]
    assert far is not None
    intr = camera_intrinsics(world.model, camera, 320, 240)
    uv = project_site(world, world.task.target_site, camera, intr)
    assert uv is not None
    x0, y0, x1, y1 = far.edges()
    # The dial's target site is on the knob, 1 cm in front of the panel: from above it lies
    # just outside the panel's box (by the panel-to-knob distance, ~10 px here).
    slack = 12.0 if (task, camera) == ("turn_dial", "finger_cam") else 0.0
    assert x0 - slack <= uv[0] <= x1 + slack and y0 - slack <= uv[1] <= y1 + slack, (uv, far)
    if camera == "finger_cam":
        near = view.boxes["near"]
        assert near is not None and view.contact_px is not None
        nx0, ny0, nx1, ny1 = near.edges()
        margin = 3.0  # px: the site is on the part's surface, at its edge for the dial fin
        assert nx0 - margin <= view.contact_px[0] <= nx1 + margin
        assert ny0 - margin <= view.contact_px[1] <= ny1 + margin


def test_projection_agrees_with_segmentation(worlds: dict[str, SimWorld], kinematics: ArmKinematics) -> None:
    """A geom's centre projected through T_world_optical and K lands on that geom's pixels."""
    world = worlds["turn_dial"]
    place_fingertip(world, kinematics, np.array([0.50, 0.0, 0.45]))
    for camera in ("finger_cam", "fixed_cam"):
        r = SegmentationRenderer(world, camera, 320, 240)
        try:
            r.update(world.data)
            seg = r.render_segmentation()
        finally:
            r.close()
        gid = world.model.geom("dial_panel").id
        data = mujoco.MjData(world.model)
        data.qpos[:] = world.data.qpos
        mujoco.mj_kinematics(world.model, data)
        uv, front = project_points(np.array(data.geom_xpos[gid]), T_world_optical(world, camera), r.intrinsics)
        assert front[0]
        u, v = (round(float(x)) for x in uv[0])
        assert seg[v, u, 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
        # The panel's centre is inside the box; in front of it may be the knob or fin.
        assert seg[v, u, 0] in {gid, world.model.geom("dial_knob").id, world.model.geom("dial_fin").id}


def test_parts_exist_and_errors(worlds: dict[str, SimWorld]) -> None:
    for task, parts in TASK_PARTS.items():
        model = worlds[task].model
        for name in parts.far + parts.near:
            assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name) >= 0, name
    with pytest.raises(ConfigError, match="task"):
        task_parts("juggle")
    with pytest.raises(ConfigError, match="plane"):
        task_parts("open_cap").geoms("middle")
    with pytest.raises(ConfigError, match="site"):
        site_position_m(worlds["open_cap"], "no_such_site")
