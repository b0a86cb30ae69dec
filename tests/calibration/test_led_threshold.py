"""The LED-threshold calibration (pbhw.calibration.led_threshold / led_stations): on the sim rig
the scripted robot holds the finger over the table at known distances; the threshold chosen
from those frames labels near (<= 1 cm) against far (>= 2 cm) surface pixels of other frames
(other distances, and tilted views with a range of depths in one frame) with >= 99 % accuracy
against the depth render; the sensing pipeline takes it from the file; bad input is a clear
error."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from pbhw.calibration.calibration_file import write_calibration
from pbhw.calibration.led_stations import (
    RobotStage,
    Station,
    StationPlan,
    collect_stations,
    sim_start_over_spot,
    sim_surface_z_m,
    surface_floor_config,
)
from pbhw.calibration.led_threshold import calibrate_led_threshold, choose_threshold, on_frame_scores, pixel_accuracy
from pbhw.calibration.led_threshold_file import FAR_MIN_M, NEAR_MAX_M, led_threshold_path, load_led_threshold
from pbhw.control.reach import reach_targets
from pbhw.control.workspace import R_O_EE_DOWN
from pbhw.errors import CalibrationError
from pbhw.franka_constants import Q_READY_RAD
from pbhw.interfaces import ExposureSettings, LedPattern
from pbhw.rig import Rig, open_rig, resolve_config
from pbhw.samples import ImageSample, RobotState
from pbhw.sensing.led_sync import FrameLabel, LabelledFrame
from pbhw.sensing.pipeline import SensingPipeline
from pbhw.sensing.proximity import DEFAULT_THRESHOLD

SPOT_XY_M = (0.35, -0.25)


def _rot_x(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


class TiltedStage:
    """Held-out placements the calibration never saw: the finger at a height over the table,
    tilted about its x axis (so one frame holds surfaces from a few mm to far beyond the LED's
    reach). The sim plays the operator: the arm is put at each pose, then held by the OSC."""

    def __init__(self, rig: Rig, specs: list[tuple[float, float]]) -> None:
        self.rig, self.specs = rig, list(specs)

    def present(self, distance_m: float | None, hold_s: float, poll: Callable[[bool], None]) -> float:
        height, tilt = self.specs.pop(0)
        p = np.array([*SPOT_XY_M, height])
        world = self.rig.world
        assert world is not None
        R = _rot_x(tilt) @ R_O_EE_DOWN
        world.reset(self.rig.kinematics.inverse_kinematics(p, R, Q_READY_RAD, q_posture=Q_READY_RAD))
        t0: list[float] = []

        def on_tick(state: RobotState) -> None:
            t0.append(state.time) if not t0 else None
            poll(state.time - t0[0] >= 0.1)

        reach_targets(self.rig, p[None, :], move_s=0.1, hold_s=0.1 + hold_s, on_tick=on_tick)
        return height


def test_threshold_labels_held_out_pixels_against_depth_truth(tmp_path: Path) -> None:
    from pbhw.sim.camera_renderer import CameraRenderer

    config = surface_floor_config(resolve_config("sim", task="open_cap", seed=5), 0.0)
    with open_rig(config=config) as rig:
        world = rig.world
        assert world is not None
        surface = sim_surface_z_m(rig)
        assert surface == pytest.approx(0.0)
        sim_start_over_spot(rig, SPOT_XY_M, 0.10, surface)
        board = config.board
        pattern = LedPattern(period_s=board.led_period_s, duty=board.led_duty)
        plan = StationPlan(calibration_m=(None, 0.02, 0.01, 0.005), validation_m=(), hold_s=0.3)
        run = collect_stations(rig.finger_camera, rig.board, RobotStage(rig, surface, SPOT_XY_M), plan, pattern)
        cam = config.finger_camera
        result = calibrate_led_threshold(
            run.stations, run.labels, run.exposure, width_px=cam.width_px, height_px=cam.height_px
        )
        t = result.threshold.threshold
        assert 0.0 < t < DEFAULT_THRESHOLD  # 1 cm in the sim model scores below the uncalibrated default
        assert result.choice.near_accuracy >= 0.99 and result.choice.far_accuracy >= 0.99
        assert run.exposure.locked and rig.finger_camera.exposure().locked

        # Held-out frames, with the depth of every pixel's surface from a depth render at capture.
        renderer = CameraRenderer(world, "finger_cam", cam.width_px, cam.height_px)
        m = world.model
        skin_z_m = float(m.site("fingertip").pos[2] - m.cam("finger_cam").pos[2])
        truth: dict[int, np.ndarray] = {}

        def record(frame: ImageSample) -> None:
            renderer.update(world.data)
            depth = renderer.render_depth_m()
            truth[frame.seq] = np.where(depth > 0.0, depth - skin_z_m, np.inf)

        specs = [(0.0085, 0.0), (0.003, 0.0), (0.025, 0.0), (0.012, 20.0), (0.007, -25.0)]
        held_out = StationPlan(calibration_m=(), validation_m=tuple(h for h, _ in specs), hold_s=0.3)
        val = collect_stations(
            rig.finger_camera, rig.board, TiltedStage(rig, specs), held_out, pattern, None, None, record
        )
        renderer.close()
        totals = np.zeros(4, dtype=int)
        totals_default = np.zeros(4, dtype=int)
        mixed_frames = 0
        for station in val.stations:
            for frame, score in on_frame_scores(station.frames, val.labels, result.threshold.proximity_config()):
                d = truth[frame.seq]
                counts = pixel_accuracy(score, d, t)
                totals += counts
                totals_default += pixel_accuracy(score, d, DEFAULT_THRESHOLD)
                mixed_frames += counts[0] > 1000 and counts[2] > 1000
        n_near, ok_near, n_far, ok_far = totals
        assert n_near > 100_000 and n_far > 100_000 and mixed_frames >= 2, (totals, mixed_frames)
        print(f"held-out pixels: near {ok_near}/{n_near} = {ok_near / n_near:.5f}, far {ok_far}/{n_far} = "
              f"{ok_far / n_far:.5f}; threshold {t:.4f}, margin {result.threshold.margin:.4f}; default "
              f"{DEFAULT_THRESHOLD}: near {totals_default[1] / n_near:.5f}")  # fmt: skip
        assert ok_near / n_near >= 0.99 and ok_far / n_far >= 0.99, totals
        assert totals_default[1] / n_near < ok_near / n_near  # the calibration matters at the 1 cm edge

        # The sensing pipeline takes the threshold (and the locked exposure) from the file.
        calib_dir = tmp_path / "calib"
        write_calibration(led_threshold_path(calib_dir), result.to_file("sim"))
        rig.finger_camera.lock_exposure(ExposureSettings(0.004, 2.0, 5000.0, True))
        pipeline = SensingPipeline(rig, calib_dir)
        assert pipeline.proximity.config.threshold == pytest.approx(t)
        assert rig.finger_camera.exposure().exposure_s == pytest.approx(run.exposure.exposure_s)
        assert rig.finger_camera.exposure().gain == pytest.approx(run.exposure.gain)


# ----------------------------------------------------------------------------- synthetic runs
def _synthetic_station(
    distance_m: float | None, led_counts: float, rng: np.random.Generator, seq0: int, purpose: str = "calibration"
) -> tuple[Station, dict[int, LabelledFrame]]:
    """Frames off, on, off, ... of a flat grey surface; on frames add ``led_counts`` of red."""
    frames, labels = [], {}
    for k in range(9):
        seq, on = seq0 + k, k % 2 == 1
        rgb = np.full((48, 64, 3), 80.0) + 2.0 * rng.standard_normal((48, 64, 3))
        rgb[..., 0] += led_counts if on else 0.0
        t = seq * 0.03
        frames.append(ImageSample(t, t, seq, np.clip(rgb + 0.5, 0, 255).astype(np.uint8), 0.005))
        labels[seq] = LabelledFrame(seq, t, FrameLabel.ON if on else FrameLabel.OFF, float(on), 80.0)
    distance = math.inf if distance_m is None else distance_m
    return Station(distance_m, distance, purpose, tuple(frames)), labels


def _synthetic_run(led_by_distance: dict[float | None, float], seed: int = 0) -> tuple[list[Station], dict]:
    rng = np.random.default_rng(seed)
    stations, labels = [], {}
    for i, (d, led) in enumerate(led_by_distance.items()):
        st, lab = _synthetic_station(d, led, rng, 100 * i)
        stations.append(st)
        labels |= lab
    return stations, labels


EXPOSURE = ExposureSettings(0.005, 1.0, 6500.0, True)


def test_choice_file_round_trip_and_bad_input(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    choice = choose_threshold(0.08 + 0.01 * rng.standard_normal(50_000), 0.01 * rng.standard_normal(50_000))
    assert choice.threshold == pytest.approx(0.04, abs=0.002)  # halfway between equal-width populations
    assert choice.near_accuracy > 0.99 and choice.far_accuracy > 0.99 and choice.margin > 0
    with pytest.raises(CalibrationError, match="no separation"):
        choose_threshold(0.01 + 0.01 * rng.standard_normal(10_000), 0.01 * rng.standard_normal(10_000))

    stations, labels = _synthetic_run({None: 0.0, 0.02: 0.0, 0.01: 6.0, 0.005: 25.0})
    result = calibrate_led_threshold(stations, labels, EXPOSURE, width_px=64, height_px=48)
    assert 0.0 < result.threshold.threshold < 6.0 / 125.0
    path = write_calibration(tmp_path / "led.json", result.to_file("sim"))
    loaded = load_led_threshold(path, rig="sim", width_px=64, height_px=48)
    assert loaded.threshold == pytest.approx(result.threshold.threshold) and loaded.exposure == EXPOSURE
    assert loaded.proximity_config().threshold == pytest.approx(loaded.threshold)
    with pytest.raises(CalibrationError, match="rerun `pbhw calibrate led` at this image size"):
        load_led_threshold(path, width_px=320, height_px=240)
    with pytest.raises(CalibrationError, match="rig 'sim'"):
        load_led_threshold(path, rig="bench")

    never_lit, lab = _synthetic_run({None: 0.0, 0.02: 0.0, 0.01: 0.0, 0.005: 0.0})
    with pytest.raises(CalibrationError, match="never seen blinking"):
        calibrate_led_threshold(never_lit, lab, EXPOSURE, width_px=64, height_px=48)
    overlapping, lab = _synthetic_run({None: 0.0, 0.02: 0.0, 0.01: 0.4, 0.005: 6.0})
    with pytest.raises(CalibrationError, match="no separation between near and far"):
        calibrate_led_threshold(overlapping, lab, EXPOSURE, width_px=64, height_px=48)
    no_far, lab = _synthetic_run({0.01: 6.0, 0.005: 25.0})
    with pytest.raises(CalibrationError, match="20 mm or farther"):
        calibrate_led_threshold(no_far, lab, EXPOSURE, width_px=64, height_px=48)
    unlabelled = {seq: LabelledFrame(seq, 0.0, FrameLabel.MIXED, 0.5, 80.0) for seq in labels}
    with pytest.raises(CalibrationError, match="never seen blinking"):
        calibrate_led_threshold(stations, unlabelled, EXPOSURE, width_px=64, height_px=48)
    off_target = [Station(0.01, 0.0135, "calibration", stations[2].frames)]
    with pytest.raises(CalibrationError, match="did not reach it"):
        calibrate_led_threshold(off_target, labels, EXPOSURE, width_px=64, height_px=48)
    assert NEAR_MAX_M < FAR_MIN_M


class _SilentBoard:
    """A board whose LED never reports an edge (not wired, or no firmware pattern)."""

    def set_led_pattern(self, pattern: LedPattern | None) -> None:
        pass

    def led_edges(self) -> list:
        return []


class _StillCamera:
    def __init__(self) -> None:
        self._exposure = ExposureSettings(0.005, 1.0, 6500.0, False)

    def exposure(self) -> ExposureSettings:
        return self._exposure

    def lock_exposure(self, settings: ExposureSettings) -> None:
        self._exposure = settings

    def latest(self) -> None:
        return None


class _NominalStage:
    def present(self, distance_m: float | None, hold_s: float, poll: Callable[[bool], None]) -> float:
        poll(True)
        return math.inf if distance_m is None else distance_m


def test_led_that_never_blinks_is_a_clear_error() -> None:
    with pytest.raises(CalibrationError, match="the LED never blinked"):
        collect_stations(_StillCamera(), _SilentBoard(), _NominalStage(), StationPlan(), LedPattern())  # type: ignore[arg-type]


def test_command_registers_with_help(capsys: pytest.CaptureFixture[str]) -> None:
    import argparse

    from pbhw.calibration import led_command

    parser = argparse.ArgumentParser(prog="pbhw calibrate")
    led_command.add_parser(parser.add_subparsers(dest="command", required=True))
    with pytest.raises(SystemExit) as help_exit:
        parser.parse_args(["led", "--help"])
    assert help_exit.value.code == 0 and "finger_camera_led.json" in capsys.readouterr().out
    args = parser.parse_args(["led", "--stage", "operator", "--hold-s", "0.2"])
    assert args.func is led_command.run and args.stage == "operator" and args.spot == led_command.DEFAULT_SPOT_XY_M
