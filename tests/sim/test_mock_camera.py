"""The MuJoCo-rendered camera mocks: geometry against independent truth, timing, noise,
staleness, lifecycle and every fault kind."""

from __future__ import annotations

import dataclasses
import itertools
import math
import warnings
from collections.abc import Callable, Iterator

import mujoco
import numpy as np
import pytest

from pbhw.errors import (
    ConfigError,
    DeviceDisconnectedError,
    InvalidCommandError,
    NotConnectedError,
    StaleDataError,
)
from pbhw.interfaces import ExposureSettings, RgbCamera, RgbdCamera
from pbhw.rig_config import CameraConfig, FaultConfig, RigConfig, default_config_path, load_rig_config
from pbhw.samples import ImageSample
from pbhw.sim.camera_geometry import T_world_optical, camera_intrinsics, intrinsics_from_fovy
from pbhw.sim.camera_renderer import SKIN_GEOM_GROUP, CameraRenderer, offscreen_settings
from pbhw.sim.mock_camera import MockRgbCamera, MockRgbdCamera
from pbhw.sim.scene import build_scene_spec
from pbhw.sim.world import SimWorld

TICK_S = 1e-3
PERIOD_33HZ_S = 1.0 / 33.0

Marker = tuple[str, tuple[float, float, float], float, tuple[float, float, float]]  # name, pos, radius, rgb

# Markers added to the scene for the geometry tests: emissive, so their colour is exact.
FINGER_MARKER: Marker = ("marker_finger", (0.330, 0.030, 0.300), 0.005, (0.0, 1.0, 0.0))  # green, below the finger
FIXED_MARKER: Marker = ("marker_fixed", (0.450, 0.200, 0.080), 0.015, (0.0, 0.0, 1.0))  # blue, on the table


def rig_config(task: str = "open_cap", noise_std: float = 0.0, **changes: object) -> RigConfig:
    base = load_rig_config(default_config_path("sim"))
    finger = dataclasses.replace(base.finger_camera, noise_std=noise_std)
    fixed = dataclasses.replace(base.fixed_camera, noise_std=noise_std)
    return base.replace(task=task, finger_camera=finger, fixed_camera=fixed, **changes)


def finger_camera(world: SimWorld) -> MockRgbCamera:
    # Full brightness (image_gain 1): geometry tests threshold on the rendered colours.
    config = dataclasses.replace(world.config.finger_camera, image_gain=1.0)
    return MockRgbCamera(world, config, "finger_cam", "finger_camera")


def fixed_camera(world: SimWorld) -> MockRgbdCamera:
    return MockRgbdCamera(world, world.config.fixed_camera, "fixed_cam", "fixed_camera")


def step_until_frame(world: SimWorld, camera: MockRgbCamera, max_ticks: int = 100) -> ImageSample:
    """Step until the camera delivers a frame newer than the current one."""
    before = camera.latest()
    for _ in range(max_ticks):
        world.step()
        now = camera.latest()
        if now is not None and (before is None or now.seq != before.seq):
            return now
    raise AssertionError(f"no new frame within {max_ticks} ticks")


def frames_over(world: SimWorld, camera: MockRgbCamera, duration_s: float) -> list[ImageSample]:
    """Every distinct frame seen after each tick over ``duration_s``."""
    seen: list[ImageSample] = []
    for _ in range(round(duration_s / TICK_S)):
        world.step()
        frame = camera.latest()
        if frame is not None and (not seen or frame is not seen[-1]):
            seen.append(frame)
    return seen


@pytest.fixture
def marker_world(monkeypatch: pytest.MonkeyPatch) -> SimWorld:
    """A world whose scene has two small emissive marker spheres (no collision)."""

    def build_with_markers(task: str) -> mujoco.MjModel:
        spec = build_scene_spec(task)
        for name, pos, radius, rgb in (FINGER_MARKER, FIXED_MARKER):
            spec.add_material(name=f"{name}_mat", rgba=[*rgb, 1.0], emission=1.0, specular=0.0)
            spec.worldbody.add_geom(
                name=name,
                type=mujoco.mjtGeom.mjGEOM_SPHERE,
                size=[radius, 0, 0],
                pos=list(pos),
                material=f"{name}_mat",
                contype=0,
                conaffinity=0,
            )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # the scene's empty attach prefixes
            return spec.compile()

    monkeypatch.setattr("pbhw.sim.world.build_scene", build_with_markers)
    return SimWorld(rig_config())


@pytest.fixture
def world() -> SimWorld:
    return SimWorld(rig_config())


@pytest.fixture
def finger(world: SimWorld) -> Iterator[MockRgbCamera]:
    cam = finger_camera(world)
    cam.connect()
    yield cam
    cam.close()


def project_px(K: np.ndarray, T_world_opt: np.ndarray, p_world: np.ndarray) -> tuple[np.ndarray, float]:
    """Pinhole projection (OpenCV): pixel (u, v) and optical z of a world point."""
    p_opt = np.linalg.inv(T_world_opt) @ np.append(p_world, 1.0)
    uv = (K @ (p_opt[:3] / p_opt[2]))[:2]
    return uv, float(p_opt[2])


def blob_centroid_px(rgb: np.ndarray, channel: int) -> tuple[np.ndarray, int]:
    """Centroid (u, v) and pixel count of the pure-colour pixels of ``channel``."""
    others = [c for c in range(3) if c != channel]
    mask = (rgb[..., channel] > 200) & (rgb[..., others[0]] < 40) & (rgb[..., others[1]] < 40)
    v, u = np.nonzero(mask)
    return np.array([u.mean(), v.mean()]) if len(u) else np.full(2, np.nan), len(u)


# -- geometry -------------------------------------------------------------------------------
def test_intrinsics_from_fovy_is_the_pinhole_of_the_vertical_field_of_view() -> None:
    intr = intrinsics_from_fovy(90.0, 320, 240)
    # tan(45 deg) = 1: half the image height is the focal length.
    np.testing.assert_allclose(intr.K, [[120.0, 0.0, 159.5], [0.0, 120.0, 119.5], [0.0, 0.0, 1.0]])
    assert (intr.width_px, intr.height_px) == (320, 240)
    np.testing.assert_array_equal(intr.dist, np.zeros(5))
    # A point on the top edge of the field of view lands on the top image edge (v = -0.5).
    half = math.radians(59.0) / 2
    K = intrinsics_from_fovy(59.0, 640, 480).K
    v = K[1, 1] * (-math.tan(half)) + K[1, 2]
    assert v == pytest.approx(-0.5)


def test_intrinsics_use_the_mjcf_fovy(world: SimWorld) -> None:
    assert camera_intrinsics(world.model, "finger_cam", 320, 240).K[1, 1] == pytest.approx(120.0)
    fy = 120.0 / math.tan(math.radians(59.0 / 2))
    assert camera_intrinsics(world.model, "fixed_cam", 320, 240).K[0, 0] == pytest.approx(fy)
    with pytest.raises(ConfigError, match="finger_cam"):
        camera_intrinsics(world.model, "no_such_cam", 320, 240)


@pytest.mark.parametrize(
    ("make", "marker", "channel"),
    [(finger_camera, FINGER_MARKER, 1), (fixed_camera, FIXED_MARKER, 2)],
    ids=["finger", "fixed"],
)
def test_a_world_point_projects_onto_its_rendered_marker(
    marker_world: SimWorld, make: Callable[[SimWorld], MockRgbCamera], marker: Marker, channel: int
) -> None:
    world = marker_world
    camera = make(world)
    name = marker[0]
    with camera:
        frame = step_until_frame(world, camera)
        # Independent truth: the marker centre from MuJoCo's own kinematics of the world.
        p_world = np.array(world.data.geom_xpos[world.model.geom(name).id])
        uv_expected, z_opt = project_px(camera.intrinsics.K, T_world_optical(world, camera.camera), p_world)
        uv_seen, n_px = blob_centroid_px(frame.rgb, channel)
    h, w = frame.rgb.shape[:2]
    assert 0 < uv_expected[0] < w and 0 < uv_expected[1] < h and z_opt > 0
    assert n_px >= 8, "marker not visible"
    # A half-pixel error (e.g. the principal point at w/2 instead of (w - 1)/2) fails this.
    np.testing.assert_allclose(uv_seen, uv_expected, atol=0.3)


def test_depth_at_the_projected_pixel_is_the_optical_z_of_the_surface(marker_world: SimWorld) -> None:
    world = marker_world
    camera = fixed_camera(world)
    name, _, radius_m, _ = FIXED_MARKER
    with camera:
        step_until_frame(world, camera)
        sample = camera.read_rgbd()
        T = T_world_optical(world, "fixed_cam")
        c_world = np.array(world.data.geom_xpos[world.model.geom(name).id])
        uv, z_centre = project_px(camera.intrinsics.K, T, c_world)
    # The ray through the centre meets the sphere at distance |c| - r; its optical z is that
    # distance scaled by the ray's z direction cosine.
    c_opt = (np.linalg.inv(T) @ np.append(c_world, 1.0))[:3]
    dist_m = float(np.linalg.norm(c_opt))
    z_expected = (dist_m - radius_m) * z_centre / dist_m
    u, v = np.rint(uv).astype(int)
    assert sample.depth_m[v, u] == pytest.approx(z_expected, abs=1.5e-3)
    # The table far from the marker: depth of a table point equals its optical z.
    p_table = np.array([0.30, -0.30, 0.0])
    uv_t, z_t = project_px(camera.intrinsics.K, T, p_table)
    ut, vt = np.rint(uv_t).astype(int)
    # One pixel of slant on the table is a few mm of depth: compare with a pixel's tolerance.
    dz_per_px = (
        abs(float(sample.depth_m[vt, ut + 1]) - float(sample.depth_m[vt, ut - 1])) / 2
        + abs(float(sample.depth_m[vt + 1, ut]) - float(sample.depth_m[vt - 1, ut])) / 2
    )
    assert sample.depth_m[vt, ut] == pytest.approx(z_t, abs=dz_per_px + 1e-3)


def test_optical_frame_is_the_mujoco_camera_frame_turned_about_x(world: SimWorld) -> None:
    T = T_world_optical(world, "finger_cam")
    cid = world.model.camera("finger_cam").id
    R_world_cam = np.asarray(world.data.cam_xmat[cid]).reshape(3, 3)
    # Optical z (forward) is MuJoCo's -z (the viewing direction); optical y (down) is -y (up).
    np.testing.assert_allclose(T[:3, 2], -R_world_cam[:, 2], atol=1e-12)
    np.testing.assert_allclose(T[:3, 1], -R_world_cam[:, 1], atol=1e-12)
    np.testing.assert_allclose(T[:3, 0], R_world_cam[:, 0], atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], world.data.cam_xpos[cid], atol=1e-12)
    # At the ready pose the finger points down: the finger camera looks along world -z.
    np.testing.assert_allclose(T[:3, 2], [0.0, 0.0, -1.0], atol=1e-9)


def test_finger_camera_sees_through_its_skin_and_the_fixed_camera_does_not(world: SimWorld) -> None:
    finger = CameraRenderer(world, "finger_cam", 320, 240)
    fixed = CameraRenderer(world, "fixed_cam", 320, 240)
    plain = mujoco.Renderer(world.model, 240, 320)
    try:
        assert finger.hides_skin and not fixed.hides_skin
        finger.update(world.data)
        mock_img = finger.render_rgb()
        images = {}
        for skin_visible in (False, True):
            option = mujoco.MjvOption()
            option.geomgroup[3] = int(skin_visible)
            plain.update_scene(world.data, "finger_cam", option)
            images[skin_visible] = plain.render()
        np.testing.assert_array_equal(mock_img, images[False])
        # The skin sits 2 mm in front of the lens and would tint the whole view.
        assert np.abs(images[True].astype(int) - images[False]).mean() > 5.0
    finally:
        plain.close()
        finger.close()
        fixed.close()


# -- timing and content ---------------------------------------------------------------------
def test_one_pass_colour_and_depth_are_those_of_mujocos_own_renders(world: SimWorld) -> None:
    for _ in range(50):
        world.step()
    for camera in ("finger_cam", "fixed_cam"):
        ours = CameraRenderer(world, camera, 320, 240)
        with offscreen_settings(world.model, 320, 240):
            plain = mujoco.Renderer(world.model, 240, 320)
        try:
            for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION):
                plain.scene.flags[flag] = 0
            ours.update(world.data)
            rgb, depth = ours.render(depth=True)
            assert depth is not None
            plain.update_scene(ours.snapshot_data, ours.mjv_camera, ours.option)
            np.testing.assert_array_equal(rgb, plain.render())
            plain.enable_depth_rendering()  # MuJoCo's separate (segmentation-mode) depth pass
            theirs = plain.render()
            theirs[theirs >= 0.999 * world.model.vis.map.zfar * world.model.stat.extent] = 0.0
            plain.enable_segmentation_rendering()
            seg = plain.render()
            skin = (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)) & np.isin(
                seg[..., 0], np.flatnonzero(world.model.geom_group == SKIN_GEOM_GROUP)
            )
            # Identical, bit for bit, except through the transparent skin, which MuJoCo's
            # segmentation pass draws opaque and the colour pass leaves out of the depth buffer.
            np.testing.assert_array_equal(depth[~skin], theirs[~skin])
            assert (camera == "fixed_cam") == bool(skin.any())
            assert (depth[skin] != theirs[skin]).all()
        finally:
            plain.close()
            ours.close()


def test_frames_keep_the_exposure_and_noise_of_the_config_independent_across_frames() -> None:
    """Against independent truth: a plain mujoco.Renderer image times the configured gain."""
    base = load_rig_config(default_config_path("sim"))
    world = SimWorld(base)
    gain, std = base.finger_camera.image_gain, base.finger_camera.noise_std
    cam = MockRgbCamera(world, base.finger_camera, "finger_cam", "finger_camera")
    plain = mujoco.Renderer(world.model, 240, 320)
    option = mujoco.MjvOption()
    option.geomgroup[3] = 0
    noise = []
    with cam:
        for _ in range(4):
            frame = step_until_frame(world, cam)
            assert cam.led_on_fraction(frame.seq) == 0.0  # far from any surface: no LED light
            plain.update_scene(world.data, "finger_cam", option)
            noise.append(frame.rgb.astype(float) - gain * plain.render())
    plain.close()
    for n in noise:
        assert abs(n.mean()) < 0.05  # exposure: the gain, nothing more
        assert n.std() == pytest.approx(math.hypot(std, math.sqrt(1 / 12)), rel=0.03)
    for a, b in itertools.pairwise(noise):
        assert abs(np.corrcoef(a.ravel(), b.ravel())[0, 1]) < 0.01


def test_frames_come_at_33Hz_on_the_sim_clock(world: SimWorld, finger: MockRgbCamera) -> None:
    t_connect = world.clock.now()
    frames = frames_over(world, finger, 0.5)
    assert [f.seq for f in frames] == list(range(len(frames)))
    assert len(frames) == math.floor(0.5 / PERIOD_33HZ_S) + 1  # frame 0 is due at connect
    for k, f in enumerate(frames):
        due = t_connect + k * PERIOD_33HZ_S
        assert due - 1e-9 <= f.time < due + TICK_S + 1e-9  # captured at the first tick >= due
        assert f.host_time == f.time
        assert f.exposure_s == world.config.finger_camera.exposure_s
        assert f.rgb.shape == (240, 320, 3) and f.rgb.dtype == np.uint8
    gaps = np.diff([f.time for f in frames])
    assert set(np.round(gaps * 1e3).astype(int)) <= {30, 31}
    assert finger.health().counters["frames"] == len(frames)
    assert finger.frame_period_s == pytest.approx(PERIOD_33HZ_S)


def test_same_seed_same_images_and_noise_of_the_configured_std() -> None:
    def run(seed: int, noise_std: float) -> list[np.ndarray]:
        w = SimWorld(rig_config(noise_std=noise_std, seed=seed))
        with finger_camera(w) as cam:
            return [step_until_frame(w, cam).rgb.copy() for _ in range(3)]

    a, b, c = run(7, 2.0), run(7, 2.0), run(8, 2.0)
    clean = run(7, 0.0)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert any(not np.array_equal(x, z) for x, z in zip(a, c, strict=True))
    diff = a[0].astype(float) - clean[0]
    unclipped = (clean[0] > 10) & (clean[0] < 245)
    assert diff[unclipped].mean() == pytest.approx(0.0, abs=0.05)
    assert diff[unclipped].std() == pytest.approx(2.0, rel=0.05)


def test_rgbd_frames_carry_registered_depth_in_metres(world: SimWorld) -> None:
    cam = fixed_camera(world)
    assert isinstance(cam, RgbdCamera)
    with cam:
        assert cam.latest_rgbd() is None
        step_until_frame(world, cam)
        rgbd = cam.read_rgbd()
        img = cam.read()
    assert rgbd.depth_m.shape == (240, 320) and rgbd.depth_m.dtype == np.float32
    assert (rgbd.time, rgbd.seq) == (img.time, img.seq)
    np.testing.assert_array_equal(rgbd.rgb, img.rgb)
    valid = rgbd.depth_m > 0
    # The top corners of the view are beyond the floor (no return, 0); all else is > 0.5 m away.
    assert not valid[0, :40].any() and not valid[0, -40:].any() and valid.mean() > 0.5
    assert rgbd.depth_m[valid].min() > 0.5 and rgbd.depth_m[valid].max() < 10.0  # floor edge: 5.5 m
    assert not rgbd.rgb.flags.writeable and not rgbd.depth_m.flags.writeable


# -- staleness and lifecycle ----------------------------------------------------------------
def test_latest_is_none_and_read_is_stale_before_the_first_frame(finger: MockRgbCamera) -> None:
    assert finger.latest() is None
    with pytest.raises(StaleDataError):
        finger.read()


def test_read_raises_stale_when_the_frame_is_too_old(world: SimWorld, finger: MockRgbCamera) -> None:
    frame = step_until_frame(world, finger)
    assert finger.read() is frame
    for _ in range(6):
        world.step()
    with pytest.raises(StaleDataError) as info:
        finger.read(max_age_s=0.005)
    assert info.value.age_s == pytest.approx(0.006)
    assert finger.read(max_age_s=0.01) is frame
    assert finger.health().counters["stale_reads"] == 1
    with pytest.raises(ValueError, match="max_age_s"):
        finger.read(max_age_s=0.0)


def test_lifecycle_guards_idempotent_close_and_reconnect(world: SimWorld) -> None:
    cam = finger_camera(world)
    assert isinstance(cam, RgbCamera)
    with pytest.raises(NotConnectedError, match="finger_camera"):
        cam.latest()
    assert not cam.health().connected
    cam.connect()
    step_until_frame(world, cam)
    cam.close()
    cam.close()
    frames = cam.health().counters["frames"]
    for _ in range(100):
        world.step()  # no hook left behind: nothing is captured
    assert cam.health().counters["frames"] == frames
    with pytest.raises(NotConnectedError):
        cam.read()
    with cam:
        assert cam.latest() is None  # a new session starts afresh
        assert step_until_frame(world, cam).seq == 0
    assert not cam.is_connected


def test_exposure_is_lockable_and_recorded_in_frames(world: SimWorld, finger: MockRgbCamera) -> None:
    settings = finger.exposure()
    assert not settings.locked and settings.exposure_s == world.config.finger_camera.exposure_s
    finger.lock_exposure(ExposureSettings(exposure_s=0.002, gain=2.0, white_balance_K=5000.0, locked=False))
    assert finger.exposure() == ExposureSettings(0.002, 2.0, 5000.0, True)
    assert step_until_frame(world, finger).exposure_s == 0.002
    with pytest.raises(InvalidCommandError, match="frame period"):
        finger.lock_exposure(ExposureSettings(0.05, 1.0, 5000.0, True))
    with pytest.raises(InvalidCommandError, match="gain"):
        finger.lock_exposure(ExposureSettings(0.001, float("nan"), 5000.0, True))


# -- faults ---------------------------------------------------------------------------------
def faulty_world(*faults: FaultConfig) -> SimWorld:
    return SimWorld(rig_config(faults=faults))


def test_drop_skips_frames_and_leaves_a_seq_gap() -> None:
    world = faulty_world(FaultConfig(device="finger_camera", kind="drop", start_s=0.1, duration_s=0.1))
    with finger_camera(world) as cam:
        frames = frames_over(world, cam, 0.3)
        health = cam.health()
    times = np.array([f.time for f in frames])
    assert not ((times >= 0.1) & (times < 0.2)).any()
    seqs = np.array([f.seq for f in frames])
    gap = np.diff(seqs)
    assert gap.max() == health.counters["dropped"] + 1 and (gap == 1).sum() == len(gap) - 1
    assert health.counters["dropped"] == 3  # slots due at 4, 5, 6 periods: 121, 152, 182 ms
    assert health.ok  # a drop is not a failure of the device


def test_probabilistic_drop_is_deterministic_per_seed() -> None:
    def seqs(seed: int) -> list[int]:
        fault = FaultConfig(device="finger_camera", kind="drop", probability=0.5)
        world = SimWorld(rig_config(faults=(fault,), seed=seed))
        with finger_camera(world) as cam:
            return [f.seq for f in frames_over(world, cam, 0.4)]

    a = seqs(3)
    assert a == seqs(3)
    assert 0 < len(a) < 14  # 14 slots in 0.4 s; about half survive


def test_late_frames_arrive_delay_later() -> None:
    fault = FaultConfig(device="finger_camera", kind="late", start_s=0.05, duration_s=0.1, delay_s=0.012)
    world = faulty_world(fault)
    with finger_camera(world) as cam:
        frames = frames_over(world, cam, 0.25)
        assert cam.health().counters["late"] == 3
    late = [f for f in frames if 0.05 <= f.time < 0.15]
    assert len(late) == 3
    for f in late:
        assert f.host_time - f.time == pytest.approx(0.012, abs=1e-9)
    assert all(f.host_time == f.time for f in frames if f not in late)


def test_freeze_repeats_the_last_frame_which_goes_stale() -> None:
    world = faulty_world(FaultConfig(device="finger_camera", kind="freeze", start_s=0.1, duration_s=0.2))
    with finger_camera(world) as cam:
        while world.clock.now() < 0.1 - 1e-9:
            world.step()
        last = cam.latest()
        assert last is not None and last.time == pytest.approx(0.091)  # slot 3, due at 90.9 ms
        while world.clock.now() + TICK_S - last.time <= 3 * PERIOD_33HZ_S:  # default max age
            world.step()
            assert cam.latest() is last  # the same frame, its timestamps frozen
        assert cam.read() is last
        world.step()
        with pytest.raises(StaleDataError):
            cam.read()
        assert not cam.health().ok
        while world.clock.now() < 0.32 - 1e-9:
            world.step()
        fresh = cam.read()
        assert fresh.time > 0.3 and fresh.seq > last.seq + 1
        assert cam.health().counters["frozen"] == fresh.seq - last.seq - 1


def test_disconnect_raises_and_reports_unhealthy_then_recovers() -> None:
    world = faulty_world(FaultConfig(device="fixed_camera", kind="disconnect", start_s=0.05, duration_s=0.1))
    with fixed_camera(world) as cam:
        step_until_frame(world, cam)
        while world.clock.now() < 0.06:
            world.step()
        for call in (cam.read, cam.latest, cam.read_rgbd, cam.latest_rgbd):
            with pytest.raises(DeviceDisconnectedError, match="fixed_camera"):
                call()
        health = cam.health()
        assert not health.connected and not health.ok
        assert cam.is_connected  # the session is still open; the link is down
        while world.clock.now() < 0.2:
            world.step()
        frame = cam.read()
        assert frame.time >= 0.15 and cam.health().ok
        assert cam.health().counters["disconnected"] >= 3


def test_a_camera_rejects_faults_it_cannot_have() -> None:
    world = faulty_world(FaultConfig(device="finger_camera", kind="reflex"))
    with pytest.raises(ConfigError, match="reflex"):
        finger_camera(world)


def test_faults_of_other_devices_do_not_touch_the_camera() -> None:
    world = faulty_world(FaultConfig(device="fixed_camera", kind="disconnect"))
    with finger_camera(world) as cam:
        assert len(frames_over(world, cam, 0.1)) == 4
        assert cam.health().ok


def test_a_camera_config_larger_than_the_default_framebuffer_renders(world: SimWorld) -> None:
    config = CameraConfig(width_px=800, height_px=600, noise_std=0.0)
    with MockRgbCamera(world, config, "fixed_cam", "fixed_camera") as cam:
        assert step_until_frame(world, cam).rgb.shape == (600, 800, 3)
    assert world.model.vis.global_.offwidth == 640  # the shared model is left as it was


# -- finger LED model and frame jitter ------------------------------------------------------
def test_frame_jitter_perturbs_intervals_within_the_fraction_and_is_seeded() -> None:
    def times(seed: int) -> np.ndarray:
        base = rig_config(seed=seed)
        w = SimWorld(base.replace(finger_camera=dataclasses.replace(base.finger_camera, frame_jitter_frac=0.2)))
        with finger_camera(w) as cam:
            return np.array([f.time for f in frames_over(w, cam, 1.0)])

    a = times(3)
    np.testing.assert_array_equal(a, times(3))
    gaps = np.diff(a)
    assert gaps.min() >= 0.8 * PERIOD_33HZ_S - TICK_S and gaps.max() <= 1.2 * PERIOD_33HZ_S + TICK_S
    assert gaps.std() > 0.0025  # uniform +-20 % of 30 ms: std 3.5 ms
    assert not np.array_equal(a, times(4))


def test_led_light_is_a_depth_falloff_reaching_zero_by_1p5cm() -> None:
    from pbhw.sim.finger_led_light import led_light_counts

    d = np.array([0.0, 0.005, 0.010, 0.0149, 0.0151, 0.03], np.float32)
    light = led_light_counts(d[None, :] + np.float32(0.01), 0.01, 150.0, 0.0035, 0.015)[0]
    assert light[0] == pytest.approx(150.0)
    assert np.all(np.diff(light) <= 0) and light[2] < 0.06 * 150 and light[3] < 0.5
    assert light[4] == 0.0 and light[5] == 0.0
    assert led_light_counts(np.zeros((1, 1), np.float32), 0.01, 150.0, 0.0035, 0.015)[0, 0] == 0.0  # no return


def test_finger_camera_skin_plane_is_1cm_in_front() -> None:
    world = SimWorld(rig_config())
    cam = finger_camera(world)
    assert cam.models_led and cam._skin_z_m == pytest.approx(0.010)
    assert not fixed_camera(world).models_led


def test_a_frame_read_late_is_the_frame_rendered_at_its_tick() -> None:
    """Frames are rendered when first read, from the scene, lights, LED light and noise window
    captured at their tick: reading each frame at its tick or 20 ticks later (the arm moving
    and the board's LED blinking in between) gives the same pixels, bit for bit."""
    from pbhw.interfaces.sensor_board import LedPattern
    from pbhw.rig import open_rig

    lit = {"finger": 0, "fixed": 0}

    def frames(delay_ticks: int) -> dict[tuple[str, int], tuple[np.ndarray, np.ndarray | None]]:
        seen: dict[tuple[str, int], tuple[np.ndarray, np.ndarray | None]] = {}
        due: dict[str, int] = {}
        with open_rig("sim", task="open_cap", seed=5) as rig:
            rig.board.set_led_pattern(LedPattern(period_s=0.1, duty=0.5))
            cams = {"finger": rig.finger_camera, "fixed": rig.fixed_camera}
            delivered = dict.fromkeys(cams, 0)
            tau = rig.arm.read_state().tau_J_d.copy()
            for tick in range(400):
                tau[1] = min(2.0, tau[1] + 0.01)  # the arm sags and swings: every frame differs
                rig.arm.write_torque(tau)
                rig.arm.read_state()
                for name, cam in cams.items():
                    count = cam.health().counters["frames"]  # delivered, not yet rendered
                    if count != delivered[name]:
                        delivered[name], due[name] = count, tick + delay_ticks
                    if due.get(name) != tick:
                        continue
                    frame = cam.latest()
                    depth = rig.fixed_camera.latest_rgbd().depth_m.copy() if name == "fixed" else None
                    seen[(name, frame.seq)] = (frame.rgb.copy(), depth)
                    lit[name] += bool(cam.led_on_fraction(frame.seq))
        return seen

    now, late = frames(0), frames(20)
    assert len(late) >= 20 and set(late) <= set(now)
    for key, (rgb, depth) in late.items():
        np.testing.assert_array_equal(rgb, now[key][0])
        if depth is not None:
            np.testing.assert_array_equal(depth, now[key][1])
    # The LED was on during some frames, and the fixed camera's view changed over the run.
    assert lit["finger"] >= 4
    fixed = sorted(k for k in now if k[0] == "fixed")
    assert not np.array_equal(now[fixed[0]][0], now[fixed[-1]][0])
