"""Finger-vision proximity: p_c against MuJoCo's contact points projected into the finger
image, None with nothing within 1 cm, defined results for bad input, and timing (printed)."""

from __future__ import annotations

import time
from collections.abc import Iterator

import mujoco
import numpy as np
import pytest

import pbhw
from pbhw.franka_constants import Q_READY_RAD
from pbhw.interfaces import LedPattern
from pbhw.led_sync import FrameLabel, label_frames
from pbhw.proximity import (
    DEFAULT_GAIN_COUNTS,
    ProximityConfig,
    ProximityResult,
    ProximityStatus,
    ProximityTracker,
    contact_position,
)
from pbhw.rig import Rig
from pbhw.samples import ImageSample
from pbhw.sim.mock_camera import T_world_optical
from pbhw.workspace import R_O_EE_DOWN


@pytest.fixture(scope="module")
def cap_rig() -> Iterator[Rig]:
    with pbhw.open_rig("sim", task="open_cap", seed=0) as rig:
        yield rig


def hold_and_capture(
    rig: Rig, p_tip_m: np.ndarray, duration_s: float = 0.3
) -> tuple[list[ImageSample], np.ndarray | None]:
    """Teleport the fingertip to ``p_tip_m`` (finger down), hold arm and object there, blink
    the LED and capture frames; returns the frames and the ground-truth contact pixel (mean
    of the skin's MuJoCo contact points projected with the camera intrinsics) or None."""
    world = rig.world
    assert world is not None
    m, d = world.model, world.data
    q = rig.kinematics.inverse_kinematics(p_tip_m, R_O_EE_DOWN, Q_READY_RAD, q_posture=Q_READY_RAD)
    world.reset(q, world.object_angle_rad())
    q_pin = d.qpos.copy()

    def pin() -> None:
        d.qpos[:] = q_pin
        d.qvel[:] = 0.0

    world.add_tick_hook(pin)
    try:
        mujoco.mj_forward(m, d)
        skin = m.geom("finger_skin").id
        points = [np.array(c.pos) for c in d.contact[: d.ncon] if skin in (c.geom1, c.geom2)]
        truth = None
        if points:
            p_opt = np.linalg.inv(T_world_optical(world, "finger_cam")) @ np.append(np.mean(points, axis=0), 1.0)
            truth = (rig.finger_camera.intrinsics.K @ (p_opt[:3] / p_opt[2]))[:2]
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
def test_contact_position_on_the_cap_tab_is_within_2px_of_the_contact_points(
    cap_rig: Rig, offset_m: tuple[float, float]
) -> None:
    # Skin pressed 0.5 mm into the tab, its edge clear of the (higher) lid: the contact patch
    # lies inside the camera's view (26.7 x 20 mm at the skin plane).
    p = cap_tab_top(cap_rig) + np.array([offset_m[0], offset_m[1], -0.0005])
    frames, truth = hold_and_capture(cap_rig, p)
    assert truth is not None, "the skin does not touch the tab"
    for r in contacts(cap_rig, frames):
        assert r.status is ProximityStatus.CONTACT and r.p_c is not None, r.reason
        err = float(np.hypot(r.p_c[0] - truth[0], r.p_c[1] - truth[1]))
        print(f"p_c {r.p_c[0]:.2f},{r.p_c[1]:.2f} truth {truth[0]:.2f},{truth[1]:.2f} error {err:.2f} px")
        assert err <= 2.0


def test_contact_position_pressed_flat_on_the_table_is_the_patch_centre(cap_rig: Rig) -> None:
    frames, truth = hold_and_capture(cap_rig, np.array([0.35, -0.25, -0.0005]))
    assert truth is not None
    for r in contacts(cap_rig, frames):
        assert r.p_c is not None
        assert np.hypot(r.p_c[0] - truth[0], r.p_c[1] - truth[1]) <= 2.0


@pytest.mark.parametrize("height_m", [0.012, 0.02, 0.1])
def test_nothing_within_1cm_gives_none(cap_rig: Rig, height_m: float) -> None:
    frames, truth = hold_and_capture(cap_rig, np.array([0.35, -0.25, height_m]))
    assert truth is None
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
    from pbhw.led_sync import LabelledFrame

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
