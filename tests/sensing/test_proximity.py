"""Finger-vision proximity: p_c against the skin's centre of pressure (the ground truth of
pbhw.sim.ground_truth, from MuJoCo ray casts, corroborated by MuJoCo's own contact points) on
the cap tab, the table, the tilted dial fin and the breaker rocker; None with nothing within
1 cm; defined results for bad input; the motion-tolerant score; timing (printed)."""

from __future__ import annotations

import time
from collections.abc import Iterator

import mujoco
import numpy as np
import pytest

import pbhw
from pbhw.control.workspace import R_O_EE_DOWN
from pbhw.franka_constants import Q_READY_RAD
from pbhw.interfaces import LedPattern
from pbhw.rig import Rig
from pbhw.samples import ImageSample
from pbhw.sensing.led_sync import FrameLabel, label_frames
from pbhw.sensing.proximity import (
    DEFAULT_GAIN_COUNTS,
    ProximityConfig,
    ProximityResult,
    ProximityStatus,
    contact_position,
)
from pbhw.sensing.proximity_tracker import ProximityTracker
from pbhw.sim.ground_truth import ContactTruth, ContactTruthProbe, site_position_m


@pytest.fixture(scope="module")
def cap_rig() -> Iterator[Rig]:
    with pbhw.open_rig("sim", task="open_cap", seed=0) as rig:
        yield rig


def hold_and_capture(
    rig: Rig, p_tip_m: np.ndarray, duration_s: float = 0.3, object_angle_rad: float | None = None
) -> tuple[list[ImageSample], ContactTruth]:
    """Teleport the fingertip to ``p_tip_m`` (finger down) and the task object to
    ``object_angle_rad`` (default: where it is), hold both there, blink the LED and capture
    frames; returns the frames and the ground truth of the held pose (the skin's centre of
    pressure, MuJoCo's skin contacts after a physics step)."""
    world = rig.world
    assert world is not None
    m, d = world.model, world.data
    q = rig.kinematics.inverse_kinematics(p_tip_m, R_O_EE_DOWN, Q_READY_RAD, q_posture=Q_READY_RAD)
    world.reset(q, world.object_angle_rad() if object_angle_rad is None else object_angle_rad)
    q_pin = d.qpos.copy()

    def pin() -> None:
        d.qpos[:] = q_pin
        d.qvel[:] = 0.0

    world.add_tick_hook(pin)
    try:
        mujoco.mj_forward(m, d)
        truth = ContactTruthProbe(world, "finger_cam", rig.finger_camera.intrinsics).capture()
        rig.board.led_edges()
        rig.board.set_led_pattern(LedPattern(period_s=0.1))
        frames: list[ImageSample] = []
        for _ in range(round(duration_s / world.clock.tick_s)):
            world.step()
            f = rig.finger_camera.latest()
            if f is not None and (not frames or f.seq != frames[-1].seq):
                frames.append(f)
        for _ in range(5):
            world.step()
        return frames, truth
    finally:
        world.remove_tick_hook(pin)


def press_on(rig: Rig, p_above_m: np.ndarray, object_angle_rad: float, depth_m: float = 0.0003) -> np.ndarray:
    """Fingertip position (finger down) that presses ``depth_m`` into whatever the skin meets
    first when lowered from ``p_above_m``, the object at ``object_angle_rad``: the nearest
    surface over the skin's face (26 x 19 mm), measured with the truth probe's rays."""
    world = rig.world
    assert world is not None
    skin_half_m = np.array(world.model.geom("finger_skin").size[:2])
    p = np.array(p_above_m, dtype=float)
    for clearance_m in (0.001, -depth_m):  # approach to 1 mm (rays refined there), then press
        q = rig.kinematics.inverse_kinematics(p, R_O_EE_DOWN, Q_READY_RAD, q_posture=Q_READY_RAD)
        world.reset(q, object_angle_rad)
        probe = ContactTruthProbe(world, "finger_cam", rig.finger_camera.intrinsics)
        gap = probe.capture().gap_m
        K = probe.intrinsics.K
        v, u = np.indices(gap.shape)
        z = gap + probe.skin_z_m
        with np.errstate(invalid="ignore"):
            over_skin = (np.abs((u - K[0, 2]) / K[0, 0] * z) <= skin_half_m[0]) & (
                np.abs((v - K[1, 2]) / K[1, 1] * z) <= skin_half_m[1]
            )
        nearest = float(gap[over_skin].min())
        assert 0.0 < nearest < 0.05, nearest
        p = p - np.array([0.0, 0.0, nearest - clearance_m])
    return p


def assert_on_truth(rig: Rig, frames: list[ImageSample], truth: ContactTruth) -> None:
    """The skin touches (MuJoCo), MuJoCo's contact points lie on the ray-cast surface where it
    meets the skin, and every on frame's p_c is within 2 px of the centre of pressure."""
    assert truth.touching and truth.centre_px is not None, "the skin does not touch"
    assert np.all(truth.mujoco_points_gap_m() <= 1e-4), truth.mujoco_points_gap_m()
    for r in contacts(rig, frames):
        assert r.status is ProximityStatus.CONTACT and r.p_c is not None, r.reason
        err = float(np.hypot(r.p_c[0] - truth.centre_px[0], r.p_c[1] - truth.centre_px[1]))
        print(f"p_c {r.p_c[0]:.2f},{r.p_c[1]:.2f} truth {truth.centre_px[0]:.2f},{truth.centre_px[1]:.2f} {err:.2f} px")
        assert err <= 2.0


def contacts(rig: Rig, frames: list[ImageSample]) -> list[ProximityResult]:
    labels, _ = label_frames(frames, rig.board.led_edges())
    tracker = ProximityTracker()
    for f in frames:
        tracker.add_frame(f)
    results = tracker.add_labels(labels)
    assert results, f"no on frame with off neighbours in {[lab.label.value for lab in labels]}"
    return results


def cap_tab_top(rig: Rig) -> np.ndarray:
    assert rig.world is not None
    d, m = rig.world.data, rig.world.model
    g = m.geom("cap_tab").id
    return np.array(d.geom_xpos[g]) + d.geom_xmat[g].reshape(3, 3) @ np.array([0.0, 0.0, m.geom_size[g][2]])


@pytest.mark.parametrize("offset_m", [(0.006, 0.0), (0.0065, 0.0005), (0.008, -0.0005)])
def test_contact_position_on_the_cap_tab_is_the_centre_of_pressure(cap_rig: Rig, offset_m: tuple[float, float]) -> None:
    # Skin pressed 0.5 mm into the tab, its edge clear of the (higher) lid: the contact patch
    # lies inside the camera's view (26.7 x 20 mm at the skin plane).
    p = cap_tab_top(cap_rig) + np.array([offset_m[0], offset_m[1], -0.0005])
    frames, truth = hold_and_capture(cap_rig, p)
    assert_on_truth(cap_rig, frames, truth)
    # A flat contact: MuJoCo's contact polygon has the same centre (independent of the rays).
    assert truth.centre_px is not None and len(truth.mujoco_px) >= 3
    assert np.hypot(*(truth.centre_px - truth.mujoco_px.mean(axis=0))) <= 1.0


def test_contact_position_pressed_flat_on_the_table_is_the_patch_centre(cap_rig: Rig) -> None:
    frames, truth = hold_and_capture(cap_rig, np.array([0.35, -0.25, -0.0005]))
    assert_on_truth(cap_rig, frames, truth)
    assert truth.centre_px is not None
    np.testing.assert_allclose(truth.centre_px, truth.mujoco_px.mean(axis=0), atol=1.0)


@pytest.fixture(scope="module")
def dial_rig() -> Iterator[Rig]:
    with pbhw.open_rig("sim", task="turn_dial", seed=1) as rig:
        yield rig


@pytest.mark.parametrize("angle_deg", [4.0, 25.0])
def test_contact_position_on_the_tilted_dial_fin(dial_rig: Rig, angle_deg: float) -> None:
    """The fin turned by ``angle_deg`` meets the flat skin along a line (MuJoCo reports one or
    two points on it): p_c is the centre of pressure, not the centre of the lit fin."""
    assert dial_rig.world is not None
    angle = np.radians(angle_deg)
    dial_rig.world.reset(dial_rig.world.data.qpos[dial_rig.world.arm_qpos_adr], angle)
    above = site_position_m(dial_rig.world, "dial_fin_press") + np.array([0.0, 0.0, 0.015])
    frames, truth = hold_and_capture(dial_rig, press_on(dial_rig, above, angle), object_angle_rad=angle)
    assert "dial_fin" in truth.mujoco_geoms
    assert_on_truth(dial_rig, frames, truth)


@pytest.fixture(scope="module")
def breaker_rig() -> Iterator[Rig]:
    with pbhw.open_rig("sim", task="turn_breaker", seed=2) as rig:
        yield rig


@pytest.mark.parametrize("angle_deg", [-15.0, -5.0])
def test_contact_position_on_the_breaker_rocker(breaker_rig: Rig, angle_deg: float) -> None:
    """The rocker tilted by ``angle_deg`` is touched at its marked end's edge."""
    assert breaker_rig.world is not None
    angle = np.radians(angle_deg)
    breaker_rig.world.reset(breaker_rig.world.data.qpos[breaker_rig.world.arm_qpos_adr], angle)
    above = site_position_m(breaker_rig.world, "breaker_front") + np.array([0.0, 0.0, 0.015])
    frames, truth = hold_and_capture(breaker_rig, press_on(breaker_rig, above, angle), object_angle_rad=angle)
    assert_on_truth(breaker_rig, frames, truth)


@pytest.mark.parametrize("height_m", [0.012, 0.02, 0.1])
def test_nothing_within_1cm_gives_none(cap_rig: Rig, height_m: float) -> None:
    frames, truth = hold_and_capture(cap_rig, np.array([0.35, -0.25, height_m]))
    assert not truth.touching and truth.nearest_m > 0.01
    for r in contacts(cap_rig, frames):
        assert r.p_c is None and r.status is ProximityStatus.NOTHING_NEAR, (r.area_px, r.peak_score)


def test_a_surface_8mm_away_is_seen(cap_rig: Rig) -> None:
    frames, _ = hold_and_capture(cap_rig, np.array([0.35, -0.25, 0.008]))
    assert all(r.p_c is not None for r in contacts(cap_rig, frames))


def test_default_gain_is_the_sim_led_model() -> None:
    """The LED light at the skin as the shipped sim finger camera renders it (LED gain at
    full exposure x the camera's image gain) is the proximity default."""
    from pbhw.rig import resolve_config

    finger = resolve_config("sim").finger_camera
    assert finger.led_gain_counts * finger.image_gain == pytest.approx(DEFAULT_GAIN_COUNTS)


# -- bad input ------------------------------------------------------------------------------
def image(seq: int, t: float, value: int | np.ndarray, shape: tuple[int, int] = (240, 320)) -> ImageSample:
    rgb = np.empty((*shape, 3), np.uint8)
    rgb[...] = value
    return ImageSample(time=t, host_time=t, seq=seq, rgb=rgb, exposure_s=0.005)


def test_bad_input_gives_none_with_a_reason_never_an_exception() -> None:
    ok_off, ok_on = image(0, 0.0, 80), image(1, 0.03, 80)
    cases = {
        "no LED-on": (None, ok_off, None, None),
        "no LED-off": (ok_on, None, None, None),
        "black": (image(1, 0.03, 0), ok_off, None, None),
        "saturated": (image(1, 0.03, 255), ok_off, None, None),
        "different sizes": (ok_on, image(0, 0.0, 80, (120, 160)), None, None),
        "stale": (ok_on, ok_off, None, 5.0),
        "no LED-off neighbour within reach": (ok_on, image(0, -1.0, 80), None, None),
        "not an (H, W, 3)": (ImageSample(0.03, 0.03, 1, np.zeros((4, 4), np.uint8), 0.005), ok_off, None, None),
    }
    for expected, (on, before, after, now) in cases.items():
        r = contact_position(on, before, after, now_s=now)
        assert r.p_c is None and r.status is ProximityStatus.BAD_INPUT, expected
        assert expected.lower().split()[0] in r.reason.lower(), (expected, r.reason)
    r = contact_position(ok_on, ok_off, None)
    assert r.status is ProximityStatus.BAD_INPUT and "both sides" in r.reason
    r = contact_position(ok_on, ok_off, image(2, 0.06, 80))
    assert r.status is ProximityStatus.NOTHING_NEAR


def test_tracker_skips_mixed_frames_and_reports_staleness() -> None:
    from pbhw.sensing.led_sync import LabelledFrame

    tracker = ProximityTracker()
    on = image(1, 0.03, 80)
    on.rgb.flags.writeable = True
    on.rgb[100:140, 150:170, 0] = 200
    frames = [image(0, 0.0, 80), on, image(2, 0.06, 150), image(3, 0.09, 80)]
    labels = [FrameLabel.OFF, FrameLabel.ON, FrameLabel.MIXED, FrameLabel.OFF]
    for f in frames:
        tracker.add_frame(f)
    results = tracker.add_labels(
        [LabelledFrame(f.seq, f.time, lab, 0.0, 0.0) for f, lab in zip(frames, labels, strict=True)]
    )
    assert len(results) == 1 and results[0].p_c is not None
    np.testing.assert_allclose(results[0].p_c, (159.5, 119.5), atol=0.01)
    assert tracker.latest_at(0.1).p_c is not None
    assert tracker.latest_at(1.0).status is ProximityStatus.BAD_INPUT


def test_per_frame_processing_time_at_320x240() -> None:
    rng = np.random.default_rng(0)
    off = rng.integers(0, 200, (240, 320, 3), dtype=np.uint8)
    on = off.copy()
    on[60:180, 80:240, 0] += 40
    a, b, c = (ImageSample(t, t, s, x, 0.005) for s, (t, x) in enumerate([(0.0, off), (0.03, on), (0.06, off)]))
    config = ProximityConfig()
    for _ in range(20):
        contact_position(b, a, c, config)
    times = []
    for _ in range(300):
        t0 = time.perf_counter()
        r = contact_position(b, a, c, config)
        times.append(time.perf_counter() - t0)
    assert r.p_c is not None
    median_ms, p95_ms = np.median(times) * 1e3, np.percentile(times, 95) * 1e3
    print(f"proximity per frame at 320x240: median {median_ms:.3f} ms, p95 {p95_ms:.3f} ms")


# -- the estimator on synthetic frames ------------------------------------------------------
def led_frames(gap_m: np.ndarray, scene: np.ndarray, seed: int) -> tuple[ImageSample, ImageSample, ImageSample]:
    """Off, on, off frames of a static grey ``scene`` (H, W) whose on frame carries the LED
    light of a surface ``gap_m`` (H, W) from the skin (pure exponential, sim gain and
    falloff; 12 % of it in green and blue, as the mock renders it), with the sim camera's
    2-count pixel noise."""
    from pbhw.sim.finger_led_light import LED_GREEN_BLUE_FRACTION

    rng = np.random.default_rng(seed)
    config = ProximityConfig()
    light = config.gain_counts * np.exp(-np.maximum(gap_m, 0.0) / config.falloff_m)
    colour = np.array([1.0, LED_GREEN_BLUE_FRACTION, LED_GREEN_BLUE_FRACTION])
    frames = []
    for i, lit in enumerate((False, True, False)):
        rgb = scene[..., None] + (light[..., None] * colour if lit else 0.0) + rng.normal(0.0, 2.0, (*scene.shape, 3))
        rgb = np.clip(rgb + 0.5, 0, 255).astype(np.uint8)
        frames.append(ImageSample(time=0.03 * i, host_time=0.03 * i, seq=i, rgb=rgb, exposure_s=0.005))
    return frames[0], frames[1], frames[2]


def test_centre_of_pressure_of_a_wedge_contact() -> None:
    """A bar tilted along v touching the skin at row 40: the centre of pressure of a wedge of
    weights b - slope (v - 40) is a third of the band (b / slope) below the touching row."""
    from pbhw.sim.ground_truth import skin_centre_of_pressure

    v, u = np.indices((240, 320), dtype=float)
    slope_m_px = 0.00001  # 0.01 mm per px: the dial fin turned by 7 deg
    gap = np.where((u >= 100) & (u <= 250) & (v >= 40), slope_m_px * (v - 40), np.inf)
    band_px = ProximityConfig().contact_band_m / slope_m_px
    expected = np.array([175.0, 40.0 + band_px / 3.0])
    truth, _ = skin_centre_of_pressure(gap)
    assert truth is not None
    np.testing.assert_allclose(truth, expected, atol=0.5)  # the definition, sampled on pixels
    before, on, after = led_frames(gap, np.full(gap.shape, 60.0), seed=0)
    r = contact_position(on, before, after)
    assert r.p_c is not None, r.reason
    assert np.hypot(r.p_c[0] - truth[0], r.p_c[1] - truth[1]) <= 1.0, (r.p_c, truth)


def test_score_is_unbiased_when_static_and_rejects_motion() -> None:
    """Static scene: the score is the LED light over gain without the plain minimum's bias of
    about -0.4 noise; an edge that moved between the off frames scores as its smaller
    difference (no proximity), a thin bright line that crossed a pixel does not pass the
    opening."""
    from pbhw.sensing.proximity_score import raw_score

    gap = np.full((240, 320), np.inf)
    gap[80:160, 100:220] = 0.0
    before, on, after = led_frames(gap, np.full(gap.shape, 60.0), seed=1)
    red = [np.ascontiguousarray(f.rgb[..., 0]) for f in (on, before, after)]
    raw = raw_score(red[0], red[1:], DEFAULT_GAIN_COUNTS)
    assert abs(float(raw[80:160, 100:220].mean()) - 1.0) < 0.003
    assert abs(float(raw[:60].mean())) < 0.003
    plain_min = raw_score(red[0], red[1:], DEFAULT_GAIN_COUNTS, tolerance_counts=0.0)
    assert float(plain_min[:60].mean()) < -0.006  # E[min] of two noisy differences
    # A dark-to-bright edge sweeping right through the three exposures; a 1-px bright line
    # seen only by the on frame.
    scene = [np.full((240, 320), 20.0) for _ in range(3)]
    for k, s in enumerate(scene):
        s[:, : 100 + 40 * k] = 200.0
    scene[1][:, 250] = 120.0
    frames = [
        ImageSample(0.03 * k, 0.03 * k, k, np.repeat(s.astype(np.uint8)[..., None], 3, axis=2), 0.005)
        for k, s in enumerate(scene)
    ]
    r = contact_position(frames[1], frames[0], frames[2])
    assert r.status is ProximityStatus.NOTHING_NEAR, (r.area_px, r.peak_score)


def test_config_names_a_bad_field() -> None:
    for field_name, value in (("contact_band_m", 0.0), ("falloff_m", float("nan")), ("motion_tolerance_counts", -1.0)):
        with pytest.raises(ValueError, match=field_name):
            ProximityConfig(**{field_name: value})


def test_colour_gate_rejects_a_part_swept_through_the_view() -> None:
    """An orange bar seen by the on frame only (it moved farther than its width between the
    exposures) is brighter than both off frames like LED light, but its green rose with its
    red: not near. The LED's own light on the same orange (12 % green, as the sim renders it)
    is near."""
    background = np.full((240, 320, 3), 20.0)
    orange = np.array([200.0, 130.0, 25.0])

    def sample(k: int, rgb: np.ndarray) -> ImageSample:
        return ImageSample(0.03 * k, 0.03 * k, k, np.clip(rgb + 0.5, 0, 255).astype(np.uint8), 0.005)

    swept = background.copy()
    swept[60:180, 140:170] = orange
    r = contact_position(sample(1, swept), sample(0, background), sample(2, background))
    assert r.status is ProximityStatus.NOTHING_NEAR, (r.area_px, r.peak_score)
    ungated = contact_position(
        sample(1, swept), sample(0, background), sample(2, background), ProximityConfig(green_fraction_max=0.0)
    )
    assert ungated.p_c is not None  # the gate is what rejects it
    scene = background.copy()
    scene[60:180, 140:170] = orange * 0.5
    lit = scene.copy()
    lit[60:180, 140:170] += DEFAULT_GAIN_COUNTS * np.array([1.0, 0.12, 0.12])
    r = contact_position(sample(1, lit), sample(0, scene), sample(2, scene))
    assert r.p_c is not None
    np.testing.assert_allclose(r.p_c, (154.5, 119.5), atol=0.1)


def _edge_frames(edges_px: tuple[int, int, int], gap_on_m: np.ndarray | None, seed: int) -> list[ImageSample]:
    """Off, on, off frames of a black bar (rows 60..179, from column ``edges_px[k]`` on) over
    a brown table, its end moving left between the exposures as the camera closes in; the on
    frame carries the LED light of ``gap_on_m`` (H, W) (sim gain, falloff and 12 % green and
    blue) on the bar, or none; 2-count pixel noise."""
    from pbhw.sim.finger_led_light import LED_GREEN_BLUE_FRACTION

    rng = np.random.default_rng(seed)
    config = ProximityConfig()
    frames = []
    for k, edge in enumerate(edges_px):
        rgb = np.empty((240, 320, 3))
        rgb[:] = (104.0, 84.0, 65.0)  # the table as the finger camera renders it
        rgb[60:180, edge:] = (30.0, 30.0, 30.0)  # the breaker's black rocker
        if k == 1 and gap_on_m is not None:
            light = config.gain_counts * np.exp(-np.maximum(gap_on_m, 0.0) / config.falloff_m)
            light[np.isinf(gap_on_m)] = 0.0
            rgb += light[..., None] * np.array([1.0, LED_GREEN_BLUE_FRACTION, LED_GREEN_BLUE_FRACTION])
        rgb += rng.normal(0.0, 2.0, rgb.shape)
        frames.append(ImageSample(0.03 * k, 0.03 * k, k, np.clip(rgb + 0.5, 0, 255).astype(np.uint8), 0.005))
    return frames


def test_colour_guided_neighbour_keeps_the_led_on_a_moving_edge() -> None:
    """The breaker's first touch: the rocker's end touches the skin while it still moves over
    the table in the image (12 px between the off frame before and the on frame, 4 px after).
    Where the off frame before shows the brighter table, the smaller difference loses the
    LED's light on the heaviest end of the wedge and p_c moves off the centre of pressure; the
    off frame whose green and blue predict the on frame's (the one after) keeps it. A moving
    edge without LED light stays nothing near with the choice on."""
    from pbhw.sensing.proximity import proximity_config_for_task
    from pbhw.sim.ground_truth import skin_centre_of_pressure

    v, u = np.indices((240, 320), dtype=float)
    slope_m_px = 0.00002  # the tilted rocker: 0.02 mm per px, the 1 mm band 50 px wide
    gap = np.where((v >= 60) & (v < 180) & (u >= 100), slope_m_px * (u - 100), np.inf)
    truth, _ = skin_centre_of_pressure(gap)
    assert truth is not None
    before, on, after = _edge_frames((112, 100, 96), gap, seed=4)
    breaker = proximity_config_for_task("turn_breaker")
    assert breaker.select_by_colour and not proximity_config_for_task("open_cap").select_by_colour
    plain = contact_position(on, before, after, ProximityConfig())
    guided = contact_position(on, before, after, breaker)
    assert plain.p_c is not None and guided.p_c is not None
    assert np.hypot(plain.p_c[0] - truth[0], plain.p_c[1] - truth[1]) > 2.0, (plain.p_c, truth)
    assert np.hypot(guided.p_c[0] - truth[0], guided.p_c[1] - truth[1]) <= 0.5, (guided.p_c, truth)
    moved = _edge_frames((112, 100, 96), None, seed=5)
    r = contact_position(moved[1], moved[0], moved[2], breaker)
    assert r.status is ProximityStatus.NOTHING_NEAR, (r.area_px, r.peak_score)
    bright = _edge_frames((96, 100, 112), None, seed=6)  # the bar's end moving right: table brighter
    r = contact_position(bright[1], bright[0], bright[2], breaker)
    assert r.status is ProximityStatus.NOTHING_NEAR, (r.area_px, r.peak_score)


def test_colour_choice_config_names_a_bad_field() -> None:
    for field_name, value in (("led_colour_fraction", 1.5), ("select_margin_counts", float("nan"))):
        with pytest.raises(ValueError, match=field_name):
            ProximityConfig(**{field_name: value})
