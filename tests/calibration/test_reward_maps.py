"""The reward-sensor calibration (pbhw.calibration.reward_maps): maps fitted in sim against the
object joints and read back through the board link within 1 deg of the sim joint over each
sensor's range; monotonic fits; breaker thresholds that never chatter on a noisy slow sweep;
clear errors for bad input."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import itertools
import json
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from pbhw.calibration import reward_command
from pbhw.calibration.calibration_file import write_calibration
from pbhw.calibration.reward_maps import (
    BREAKER_STATES_RAD,
    ReferenceReading,
    RewardPlan,
    calibrate_reward_sensors,
    default_references,
    fit_angle_map,
    fit_breaker,
    measure_breaker,
)
from pbhw.calibration.reward_readings import OperatorReference
from pbhw.drivers.board_calibration import (
    ADC_COUNTS_FULL_SCALE,
    BREAKER_ON_V,
    CAP_RANGE_RAD,
    BreakerCalibration,
    BreakerState,
    flex_volts,
    load_reward_calibration,
    pot_volts,
    volts_to_counts,
)
from pbhw.errors import CalibrationError
from pbhw.sim.reward_references import check_recovered_angles, sim_reward_session


class NoisyModelBoard:
    """A board with the sim's sensor models and Gaussian ADC noise, in-process: both the counts
    source and the reference setter (the angle it holds is the truth)."""

    def __init__(self, noise_counts: float, seed: int = 0) -> None:
        self.noise_counts = noise_counts
        self.rng = np.random.default_rng(seed)
        self.angle = {"cap": 0.0, "dial": 0.0, "breaker": BREAKER_STATES_RAD["off"]}

    def hold(self, sensor: str, angle_rad: float) -> None:
        self.angle[sensor] = angle_rad

    def read_counts(self, n: int) -> np.ndarray:
        volts = (
            flex_volts(self.angle["cap"]),
            pot_volts(self.angle["dial"]),
            BREAKER_ON_V * (self.angle["breaker"] > 0),
        )
        ideal = np.array([volts_to_counts(v) for v in volts])
        noisy = ideal + self.noise_counts * self.rng.standard_normal((n, 3))
        return np.clip(np.round(noisy), 0, ADC_COUNTS_FULL_SCALE).astype(np.int64)


def _session(board: NoisyModelBoard):  # type: ignore[no-untyped-def]
    @contextlib.contextmanager
    def session(_sensor: str) -> Iterator[tuple[NoisyModelBoard, NoisyModelBoard]]:
        yield board, board

    return session


@contextlib.contextmanager
def _sim_session(sensor: str) -> Iterator[tuple[object, object]]:
    with sim_reward_session(sensor, seed=3) as (source, setter, _board):
        yield source, setter


def test_sim_maps_recover_the_joint_angle_within_1_deg(tmp_path: Path) -> None:
    result = calibrate_reward_sensors(_sim_session)  # type: ignore[arg-type]
    path = write_calibration(tmp_path / "board.json", result.to_file("board", "sim"))
    calibration = load_reward_calibration(path, device="board", rig="sim")  # the file the drivers load
    pairs = check_recovered_angles(calibration, n_angles=12, seed=11)
    for sensor, pp in pairs.items():
        truth = np.array([t for t, _ in pp])
        reading = np.array([r for _, r in pp])
        lo, hi = result.fits[sensor].readings[0].angle_rad, result.fits[sensor].readings[-1].angle_rad
        assert truth.min() == pytest.approx(lo) and truth.max() == pytest.approx(hi)  # the whole range
        assert np.degrees(np.abs(reading - truth)).max() < 1.0, (sensor, np.degrees(reading - truth))
    assert result.fits["cap"].slope_sign == -1 and result.fits["dial"].slope_sign == 1  # flex falls, pot rises
    assert result.fits["cap"].degree > 1  # the flex divider is not linear in the angle
    saved = json.loads(path.read_text())
    assert saved["kind"] == "reward_sensors" and len(saved["source"]["cap"]) == 12
    b = calibration.breaker
    assert 0.0 < b.off_threshold_V < b.on_threshold_V < BREAKER_ON_V


def test_noisy_adc_fit_is_monotonic_and_within_1_deg_between_references() -> None:
    board = NoisyModelBoard(noise_counts=2.0, seed=1)
    result = calibrate_reward_sensors(_session(board), RewardPlan(samples_per_reference=16))  # type: ignore[arg-type]
    for sensor, model, rng_rad in (("cap", flex_volts, CAP_RANGE_RAD), ("dial", pot_volts, (0.0, 4.712))):
        poly = result.fits[sensor].poly
        angles = np.linspace(*rng_rad, 400)
        counts = np.array([volts_to_counts(model(a)) for a in angles])
        err = np.degrees(np.abs([poly(c) - a for c, a in zip(counts, angles, strict=True)]))
        assert err.max() < 1.0, (sensor, err.max())
        slope = np.diff([poly(c) for c in np.linspace(*poly.counts_range, 500)])
        assert np.all(slope < 0) or np.all(slope > 0), sensor


def _sweep_flips(cal: BreakerCalibration, noise_V: float, seed: int) -> int:
    """State changes of the breaker's Schmitt trigger on a slow noisy sweep 0 -> 4.5 -> 0 V."""
    rng = np.random.default_rng(seed)
    ramp = np.concatenate([np.linspace(0.0, BREAKER_ON_V, 3000), np.linspace(BREAKER_ON_V, 0.0, 3000)])
    volts = ramp + noise_V * rng.standard_normal(ramp.size)
    trigger = BreakerState(cal)
    states = [trigger.update(float(v)) for v in volts]
    return sum(a != b for a, b in itertools.pairwise(states))


@pytest.mark.parametrize("noise_counts", [0.0, 25.0, 60.0])
def test_breaker_never_chatters_on_a_noisy_slow_sweep(noise_counts: float) -> None:
    board = NoisyModelBoard(noise_counts=noise_counts, seed=2)
    fit = fit_breaker(*measure_breaker(board, board, samples=200))  # the procedure's breaker step
    noise_V = noise_counts * 5.0 / ADC_COUNTS_FULL_SCALE
    assert fit.noise_V == pytest.approx(noise_V, rel=0.25, abs=1e-3)
    assert fit.band_V >= 12.0 * fit.noise_V - 1e-9
    no_debounce = dataclasses.replace(fit.calibration, debounce_samples=1)  # the band alone must hold
    for seed in range(5):
        assert _sweep_flips(no_debounce, noise_V, seed) == 2  # on once, off once
        assert _sweep_flips(fit.calibration, noise_V, seed) == 2
    if noise_counts > 0:  # the same sweep does chatter through a band narrower than the noise
        narrow = BreakerCalibration(on_threshold_V=2.26, off_threshold_V=2.24, debounce_samples=1)
        assert _sweep_flips(narrow, noise_V, 0) > 2


def _readings(angles: list[float], counts: list[float]) -> list[ReferenceReading]:
    return [ReferenceReading(a, c, 0.0, 8) for a, c in zip(angles, counts, strict=True)]


def test_bad_input_is_a_clear_error(tmp_path: Path) -> None:
    angles = list(np.linspace(0.0, 2.6, 8))
    counts = [volts_to_counts(flex_volts(a)) for a in angles]
    with pytest.raises(CalibrationError, match="need at least 5"):
        fit_angle_map("cap", _readings(angles[:3], counts[:3]))
    with pytest.raises(CalibrationError, match="not monotonic in the angle"):
        swapped = counts.copy()
        swapped[3], swapped[4] = swapped[4], swapped[3]
        fit_angle_map("cap", _readings(angles, swapped))
    with pytest.raises(CalibrationError, match="span"):
        fit_angle_map("cap", _readings(list(np.linspace(0, 0.5, 8)), counts), range_rad=CAP_RANGE_RAD)
    with pytest.raises(CalibrationError, match="hardly change"):
        fit_angle_map("cap", _readings(angles, [2000.0 + i * 0.1 for i in range(8)]))
    with pytest.raises(CalibrationError, match="held-out"):  # references set sloppily: +-3 deg
        jitter = np.radians(3.0) * np.array([1, -1, 1, -1, 1, -1, 1, -1])
        fit_angle_map("cap", _readings(list(np.array(angles) + jitter), counts), max_degree=1)
    with pytest.raises(CalibrationError, match="need at least 5"):
        plan = RewardPlan(references_rad=default_references(3))
        calibrate_reward_sensors(_session(NoisyModelBoard(0.0)), plan)  # type: ignore[arg-type]
    with pytest.raises(CalibrationError, match="no clear state change"):
        fit_breaker([0.01] * 20, [0.02] * 20)
    with pytest.raises(CalibrationError, match="too large"):
        rng = np.random.default_rng(0)
        fit_breaker(0.25 * rng.standard_normal(200), 4.5 + 0.25 * rng.standard_normal(200))
    # A file whose map is not monotonic over its range is refused on load.
    result = calibrate_reward_sensors(_session(NoisyModelBoard(0.0)))  # type: ignore[arg-type]
    calib = result.to_file("board", "sim")
    values = json.loads(json.dumps(calib.values))
    lo, hi = values["dial"]["counts_range"]
    mid = 0.5 * (lo + hi)
    values["dial"]["poly_rad_of_counts"] = [0.0, -2.0 * mid * 1e-6, 1e-6]  # a parabola turning at mid-range
    path = write_calibration(tmp_path / "board.json", dataclasses.replace(calib, values=values))
    with pytest.raises(CalibrationError, match="not monotonic"):
        load_reward_calibration(path)
    assert math.isfinite(result.breaker.band_V)


def test_operator_reference_prompts_and_aborts() -> None:
    prompts: list[str] = []
    OperatorReference(ask=lambda p: prompts.append(p) or "").hold("dial", math.radians(45.0))
    assert "turn the dial to 45.0 deg" in prompts[0]
    with pytest.raises(CalibrationError, match="aborted by the operator"):
        OperatorReference(ask=lambda p: "q").hold("breaker", 0.2618)


def test_command_registers_and_writes_the_board_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser(prog="pbhw calibrate")
    sub = parser.add_subparsers(dest="command", required=True)
    reward_command.add_parser(sub)
    with pytest.raises(SystemExit) as help_exit:
        parser.parse_args(["reward", "--help"])
    assert help_exit.value.code == 0 and "board.json" in capsys.readouterr().out
    args = parser.parse_args(["reward", "--out", str(tmp_path), "--references", "8", "--check-angles", "6"])
    assert args.func(args) == 0  # every checked angle within 1 deg of the sim joint
    assert load_reward_calibration(tmp_path / "board.json", rig="sim").cap.in_range(2000)
    assert (tmp_path / "reward_fits.png").stat().st_size > 0 and "max_error_deg" in (
        tmp_path / "reward_report.md"
    ).read_text()
