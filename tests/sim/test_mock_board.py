"""The sensor-board mock: reward readings against the object joints, the board clock, breaker
debounce, the LED (edges, period, pseudo-random pattern, its light in the finger camera),
staleness, lifecycle and faults."""

from __future__ import annotations

import dataclasses
import itertools
import math
import warnings
from collections.abc import Callable, Iterator

import mujoco
import numpy as np
import pytest

from pbhw.errors import ConfigError, DeviceDisconnectedError, InvalidCommandError, NotConnectedError, StaleDataError
from pbhw.interfaces import LedPattern, SensorBoard
from pbhw.rig_config import FaultConfig, RigConfig, default_config_path, load_rig_config
from pbhw.samples import ImageSample, LedEdge, RewardSample
from pbhw.sim.breaker_debouncer import BreakerDebouncer
from pbhw.sim.led_blink import PRBS_STRETCH, lfsr16_bits
from pbhw.sim.mock_board import BREAKER_ON_VOLTS, FIRMWARE_VERSION, MockSensorBoard
from pbhw.sim.mock_camera import MockRgbCamera
from pbhw.sim.scene import build_scene_spec
from pbhw.sim.world import SimWorld

TICK_S = 1e-3
SAMPLE_S = 0.01


def rig_config(task: str = "open_cap", **changes: object) -> RigConfig:
    return load_rig_config(default_config_path("sim")).replace(task=task, **changes)


def board_time(config: RigConfig, world_time_s: float) -> float:
    """The board clock as the config describes it (independent of the mock)."""
    b = config.board
    return world_time_s * (1.0 + b.clock_drift_ppm * 1e-6) + b.clock_offset_s


def drive_object(world: SimWorld, angle_of_t: Callable[[float], float]) -> None:
    """Pin the object joint to ``angle_of_t(t)`` after every tick, before the board samples
    (the hook is registered before the board connects)."""

    def pin() -> None:
        world.data.qpos[world.object_qpos_adr] = angle_of_t(world.clock.now())
        world.data.qvel[world.object_dof_adr] = 0.0

    world.add_tick_hook(pin)


def samples_over(world: SimWorld, board: MockSensorBoard, duration_s: float) -> list[RewardSample]:
    """Every distinct reward sample seen after each tick over ``duration_s``."""
    seen: list[RewardSample] = []
    for _ in range(round(duration_s / TICK_S)):
        world.step()
        s = board.latest_reward()
        if s is not None and (not seen or s is not seen[-1]):
            seen.append(s)
    return seen


def run(world: SimWorld, duration_s: float) -> None:
    for _ in range(round(duration_s / TICK_S)):
        world.step()


@pytest.fixture
def world() -> SimWorld:
    return SimWorld(rig_config())


@pytest.fixture
def board(world: SimWorld) -> Iterator[MockSensorBoard]:
    b = MockSensorBoard(world, world.config.board)
    b.connect()
    yield b
    b.close()


# -- readings -------------------------------------------------------------------------------
@pytest.mark.parametrize("task", ["open_cap", "turn_dial"])
def test_angle_readings_track_the_object_joint(task: str) -> None:
    world = SimWorld(rig_config(task))
    drive_object(world, lambda t: 4.0 * t)  # a ramp, 0 to 1.2 rad
    with MockSensorBoard(world, world.config.board) as board:
        samples = samples_over(world, board, 0.3)
    assert len(samples) == 31  # at 1 ms, then every 10 ms up to 300 ms
    for s in samples:
        angle = 4.0 * s.host_time
        measured, other = (
            (s.cap_angle_rad, s.dial_angle_rad)
            if task == "open_cap"
            else (
                s.dial_angle_rad,
                s.cap_angle_rad,
            )
        )
        assert measured == pytest.approx(angle, abs=1e-12)
        assert other == 0.0 and s.breaker_volts == 0.0 and not s.breaker_on


def test_readings_without_pinning_follow_the_simulated_joint() -> None:
    world = SimWorld(rig_config("turn_dial"))
    world.reset(world.data.qpos[world.arm_qpos_adr].copy(), object_angle_rad=0.8)
    with MockSensorBoard(world, world.config.board) as board:
        for _ in range(50):
            world.step()
            s = board.latest_reward()
            if s is not None and s.host_time == world.clock.now():
                assert s.dial_angle_rad == world.object_angle_rad()
        assert board.read_reward().dial_angle_rad == pytest.approx(0.8, abs=0.01)  # friction holds it


def test_breaker_volts_follow_the_rocker_side_of_centre() -> None:
    world = SimWorld(rig_config("turn_breaker"))
    drive_object(world, lambda t: 0.2 * math.sin(2 * math.pi * 4.0 * t + 0.3))
    with MockSensorBoard(world, world.config.board) as board:
        samples = samples_over(world, board, 0.5)
    for s in samples:
        angle = 0.2 * math.sin(2 * math.pi * 4.0 * s.host_time + 0.3)
        assert s.breaker_volts == (BREAKER_ON_VOLTS if angle > 0 else 0.0)
        assert s.cap_angle_rad == 0.0 and s.dial_angle_rad == 0.0
    assert {s.breaker_on for s in samples} == {True, False}


def test_breaker_state_does_not_chatter_when_the_rocker_dithers_around_centre() -> None:
    # One rocker angle per sample slot k (samples at 1, 10, 20, ... ms): +, then dithering
    # -/+ for 30 samples, then held off, then dithering in runs of two.
    script = [0.01] * 5 + [0.001 * (-1) ** (k + 1) for k in range(30)] + [-0.01] * 10 + [0.001, 0.001, -0.001] * 6
    world = SimWorld(rig_config("turn_breaker"))
    drive_object(world, lambda t: script[min(round(t / SAMPLE_S), len(script) - 1)])
    with MockSensorBoard(world, world.config.board) as board:
        samples = samples_over(world, board, (len(script) - 1) * SAMPLE_S + TICK_S)
    assert [s.seq for s in samples] == list(range(len(script)))
    volts = [s.breaker_volts for s in samples]
    state = [s.breaker_on for s in samples]
    assert volts == [BREAKER_ON_VOLTS if a > 0 else 0.0 for a in script]
    assert sum(a != b for a, b in itertools.pairwise(volts)) > 30  # the volts chatter
    assert all(state[:35])  # on throughout the first dither
    first_off = 35 + 2  # the third consecutive 0 V sample (30 ms debounce at 100 Hz)
    assert not any(state[first_off:]) and state[first_off - 1]
    assert sum(a != b for a, b in itertools.pairwise(state)) == 1


def test_debouncer_needs_consecutive_samples_beyond_the_thresholds() -> None:
    d = BreakerDebouncer(count=3, on_threshold_V=3.0, off_threshold_V=1.5)
    assert d.update(0.0) is False  # the first sample sets the state
    assert [d.update(v) for v in (5.0, 5.0, 2.0, 5.0, 5.0, 5.0)] == [False, False, False, False, False, True]
    assert [d.update(v) for v in (2.0, 2.0, 2.0, 2.0)] == [True] * 4  # inside the hysteresis band
    assert [d.update(v) for v in (1.5, 1.0, 0.0)] == [True, True, False]
    with pytest.raises(ValueError, match="count"):
        BreakerDebouncer(count=0)


# -- clock, staleness, lifecycle --------------------------------------------------------------
def test_samples_carry_board_time_at_100Hz_of_board_clock(world: SimWorld, board: MockSensorBoard) -> None:
    samples = samples_over(world, board, 0.5)
    assert [s.seq for s in samples] == list(range(len(samples)))
    for s in samples:
        assert s.time == pytest.approx(board_time(world.config, s.host_time), abs=1e-9)
    assert samples[0].time - world.config.board.clock_offset_s < 0.01
    # Slot k is due at k * 10 ms of board time: taken at the first tick at or after it.
    b0 = board_time(world.config, 0.0)
    for k, s in enumerate(samples):
        assert 0.0 <= s.time - (b0 + k * SAMPLE_S) < TICK_S * (1 + 1e-4)
    assert board.sample_period_s == SAMPLE_S


def test_read_reward_is_stale_before_the_first_sample_and_when_old(world: SimWorld, board: MockSensorBoard) -> None:
    assert board.latest_reward() is None
    with pytest.raises(StaleDataError):
        board.read_reward()
    run(world, 0.001)
    sample = board.read_reward()
    run(world, 0.006)
    with pytest.raises(StaleDataError) as info:
        board.read_reward(max_age_s=0.005)
    assert info.value.age_s == pytest.approx(0.006)
    assert board.read_reward() is sample  # within three sample periods
    assert board.health().counters["stale_reads"] == 2


def test_lifecycle_and_info(world: SimWorld) -> None:
    board = MockSensorBoard(world, world.config.board)
    assert isinstance(board, SensorBoard)
    with pytest.raises(NotConnectedError, match="board"):
        board.read_reward()
    with pytest.raises(NotConnectedError):
        board.set_led_pattern(LedPattern())
    with board:
        info = board.info()
        assert (info.firmware_version, info.protocol_version) == (FIRMWARE_VERSION, 1) == ("sim-0.1", 1)
        board.set_led_pattern(LedPattern(period_s=10.0))
        assert board.led_on
        run(world, 0.05)
        assert board.health().ok
    assert not board.led_on  # closing switches the LED off
    board.close()
    samples = board.health().counters["samples"]
    run(world, 0.05)
    assert board.health().counters["samples"] == samples  # the hook is gone
    assert not board.health().connected


# -- LED ------------------------------------------------------------------------------------
def led_id(world: SimWorld) -> int:
    return int(world.model.light("finger_led").id)


def test_led_edges_follow_the_configured_period_and_duty(world: SimWorld, board: MockSensorBoard) -> None:
    pattern = LedPattern(period_s=0.06, duty=0.25)
    board.set_led_pattern(pattern)
    run(world, 0.6)
    edges = board.led_edges()
    assert board.led_edges() == []  # read and cleared
    assert [e.on for e in edges] == [True, False] * (len(edges) // 2) + [True] * (len(edges) % 2)
    assert [e.seq for e in edges] == list(range(len(edges)))
    assert len(edges) == 20 + 1  # on at 0, 0.06, ..., 0.6; off 15 ms after each on but the last
    b0 = edges[0].time
    for i, e in enumerate(edges):
        scheduled = b0 + (i // 2) * pattern.period_s + (i % 2) * pattern.duty * pattern.period_s
        assert 0.0 <= e.time - scheduled < TICK_S * (1 + 1e-4)  # at the first tick past it
        assert e.time == pytest.approx(board_time(world.config, e.host_time), abs=1e-9)
    on_times = np.array([e.time for e in edges if e.on])
    assert np.diff(on_times).mean() == pytest.approx(0.06, abs=1e-4)
    assert bool(world.model.light_active[led_id(world)]) == edges[-1].on == board.led_on


def test_led_light_state_tracks_the_schedule_every_tick(world: SimWorld, board: MockSensorBoard) -> None:
    board.set_led_pattern(LedPattern(period_s=0.02, duty=0.5))
    t0 = world.clock.now()
    b_t0 = board_time(world.config, t0)
    for _ in range(200):
        world.step()
        phase = ((board_time(world.config, world.clock.now()) - b_t0) % 0.02) / 0.02
        if 0.06 < phase < 0.44:
            assert world.model.light_active[led_id(world)] == 1
        elif 0.56 < phase < 0.94:
            assert world.model.light_active[led_id(world)] == 0
    board.set_led_pattern(None)
    assert world.model.light_active[led_id(world)] == 0
    off = board.led_edges()[-1]
    assert not off.on
    run(world, 0.05)
    assert board.led_edges() == []


def test_lfsr_is_maximal_length_and_balanced() -> None:
    bits = lfsr16_bits(1)
    seq = [next(bits) for _ in range(2 * 65535)]
    assert seq[:65535] == seq[65535:]  # period divides 65535 ...
    for p in (3, 5, 17, 257):  # ... and is none of its proper divisors' multiples
        period = 65535 // p
        assert seq[:period] != seq[period : 2 * period]
    assert sum(seq[:65535]) == 32768  # a maximal 16-bit sequence has 2^15 ones


def test_pseudo_random_pattern_lengthens_half_periods_by_its_bit_sequence(world: SimWorld) -> None:
    def halves_ms(seed: int) -> list[int]:
        w = SimWorld(rig_config())
        with MockSensorBoard(w, w.config.board) as b:
            b.set_led_pattern(LedPattern(period_s=0.02, duty=0.5, pseudo_random=True, seed=seed))
            run(w, 0.8)
            times = np.array([e.time for e in b.led_edges()])
        return [round(x) for x in np.diff(times) * 1e3]

    a = halves_ms(5)
    assert a == halves_ms(5)
    assert a != halves_ms(6)
    assert set(a) <= {10, 15} and {10, 15} <= set(a)
    bits = lfsr16_bits(5)
    assert a == [round(10 * (1 + PRBS_STRETCH * next(bits))) for _ in a]


def test_invalid_led_patterns_are_refused(board: MockSensorBoard) -> None:
    with pytest.raises(InvalidCommandError, match="duty"):
        board.set_led_pattern(LedPattern(duty=1.0))
    with pytest.raises(InvalidCommandError, match="period"):
        board.set_led_pattern(LedPattern(period_s=float("nan")))
    assert not board.led_on


def test_the_led_lights_a_close_surface_in_the_finger_camera(monkeypatch: pytest.MonkeyPatch) -> None:
    """Board and camera together: a frame shows the LED exactly when an edge says it is on."""

    def build_with_plate(task: str) -> mujoco.MjModel:
        spec = build_scene_spec(task)
        # A grey plate 6 mm below the fingertip at the ready pose (not colliding).
        spec.worldbody.add_geom(
            name="plate",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.04, 0.04, 0.001],
            pos=[0.3069, 0.0, 0.4803 - 0.007],
            rgba=[0.3, 0.3, 0.3, 1.0],
            contype=0,
            conaffinity=0,
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            return spec.compile()

    monkeypatch.setattr("pbhw.sim.world.build_scene", build_with_plate)
    config = rig_config()
    config = config.replace(finger_camera=dataclasses.replace(config.finger_camera, noise_std=0.0))
    world = SimWorld(config)
    board = MockSensorBoard(world, config.board)
    camera = MockRgbCamera(world, config.finger_camera, "finger_cam", "finger_camera")
    with board, camera:  # the board first: its hook runs before the camera's
        board.set_led_pattern(LedPattern(period_s=0.05, duty=0.5))
        frames: list[ImageSample] = []
        for _ in range(400):
            world.step()
            f = camera.latest()
            if f is not None and (not frames or f is not frames[-1]):
                frames.append(f)
        edges = board.led_edges()
    lit = []
    for f in frames:
        last = [e for e in edges if e.host_time <= f.time][-1]
        red_excess = f.rgb[..., 0].astype(float).mean() - f.rgb[..., 1].mean()
        lit.append(last.on)
        assert (red_excess > 2.0) == last.on, f"frame at {f.time:.3f} s"
        np.testing.assert_array_equal(f.rgb[..., 1], f.rgb[..., 2])  # grey stays grey but for red
    assert any(lit) and not all(lit)


# -- faults ---------------------------------------------------------------------------------
def test_drop_loses_samples_and_edge_reports_with_seq_gaps() -> None:
    world = SimWorld(rig_config(faults=(FaultConfig(device="board", kind="drop", start_s=0.0455, duration_s=0.05),)))
    with MockSensorBoard(world, world.config.board) as board:
        board.set_led_pattern(LedPattern(period_s=0.02))
        samples = samples_over(world, board, 0.2)
        edges = board.led_edges()
        counters = board.health().counters
    times = np.array([s.host_time for s in samples])
    assert not ((times >= 0.0455) & (times < 0.0955)).any()
    assert counters["dropped"] == 5
    assert np.diff([s.seq for s in samples]).max() == 6
    assert counters["edges_dropped"] == 5 and counters["edges"] == len(edges) + 5
    assert np.diff([e.seq for e in edges]).max() == 6


def test_late_samples_arrive_delayed_and_a_long_delay_goes_stale() -> None:
    fault = FaultConfig(device="board", kind="late", start_s=0.0455, duration_s=0.1, delay_s=0.05)
    world = SimWorld(rig_config(faults=(fault,)))
    with MockSensorBoard(world, world.config.board) as board:
        run(world, 0.12)
        with pytest.raises(StaleDataError):  # the newest sample arrived, but was taken 50 ms ago
            board.read_reward()
        sample = board.read_reward(max_age_s=0.06)
        assert sample.host_time == pytest.approx(0.12)
        assert board_time(world.config, sample.host_time - 0.05) == pytest.approx(sample.time, abs=1e-9)
        run(world, 0.2)
        assert board.read_reward().host_time == pytest.approx(board.read_reward().time - 12.5, abs=1e-4)
        assert board.health().counters["late"] == 10


def test_disconnect_raises_on_every_call_then_recovers_with_a_gap() -> None:
    fault = FaultConfig(device="board", kind="disconnect", start_s=0.0455, duration_s=0.05)
    world = SimWorld(rig_config(faults=(fault,)))
    with MockSensorBoard(world, world.config.board) as board:
        board.set_led_pattern(LedPattern(period_s=0.02))
        run(world, 0.04)
        before = board.read_reward()
        run(world, 0.02)
        calls: list[Callable[[], object]] = [
            board.read_reward,
            board.latest_reward,
            board.led_edges,
            board.info,
            lambda: board.set_led_pattern(None),
        ]
        for call in calls:
            with pytest.raises(DeviceDisconnectedError, match="board"):
                call()
        health = board.health()
        assert not health.connected and not health.ok
        lit = set()
        for _ in range(30):
            world.step()
            lit.add(bool(world.model.light_active[led_id(world)]))
        assert lit == {True, False}  # the board keeps blinking while its link is down
        run(world, 0.03)
        after = board.read_reward()
        assert after.seq - before.seq > 5 and board.health().ok
        edges: list[LedEdge] = board.led_edges()
        assert all(not 0.0455 <= e.host_time < 0.0955 for e in edges)
        assert board.health().counters["disconnected"] >= 5 + 4


def test_the_board_rejects_faults_it_cannot_have() -> None:
    world = SimWorld(rig_config(faults=(FaultConfig(device="board", kind="freeze"),)))
    with pytest.raises(ConfigError, match="freeze"):
        MockSensorBoard(world, world.config.board)


def test_led_jitter_perturbs_half_periods_within_the_fraction() -> None:
    base = rig_config()
    world = SimWorld(base.replace(board=dataclasses.replace(base.board, led_jitter_frac=0.2)))
    with MockSensorBoard(world, world.config.board) as board:
        board.set_led_pattern(LedPattern(period_s=0.06))
        run(world, 3.0)
        halves = np.diff([e.time for e in board.led_edges()])
    assert halves.min() >= 0.8 * 0.03 - TICK_S and halves.max() <= 1.2 * 0.03 + TICK_S
    assert halves.std() > 0.0025


@pytest.mark.parametrize("board_first", [True, False])
def test_led_on_fraction_of_an_interval_matches_the_reported_edges(board_first: bool) -> None:
    """The fraction the camera mock integrates, asked ahead of the edges, equals what the
    edges report afterwards, whatever the order of the tick hooks."""
    from pbhw.sim.mock_board import led_on_fraction

    base = rig_config()
    world = SimWorld(base.replace(board=dataclasses.replace(base.board, led_jitter_frac=0.2)))
    board = MockSensorBoard(world, world.config.board)
    asked: list[tuple[float, float]] = []

    def ask() -> None:
        now = world.clock.now()
        asked.append((now, led_on_fraction(world, now - 0.0025, now + 0.0025)))

    if board_first:
        board.connect()
        world.add_tick_hook(ask)
    else:
        world.add_tick_hook(ask)
        board.connect()
    board.set_led_pattern(LedPattern(period_s=0.02))
    run(world, 0.5)
    edges = board.led_edges()
    board.close()
    host = [(e.host_time, e.on) for e in edges]

    def truth(t0: float, t1: float) -> float:
        lit, t, on = 0.0, t0, max((s for s in host if s[0] <= t0), default=(0.0, False))[1]
        for te, state in host:
            if t0 < te < t1:
                lit += (te - t) if on else 0.0
                t, on = te, state
        return (lit + ((t1 - t) if on else 0.0)) / (t1 - t0)

    fractions = [f for _, f in asked]
    assert {0.0, 1.0} <= set(fractions) and any(0.0 < f < 1.0 for f in fractions)
    for now, f in asked[5:-5]:
        assert f == pytest.approx(truth(now - 0.0025, now + 0.0025), abs=1e-9), now
