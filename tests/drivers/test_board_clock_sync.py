"""Clock estimation from round trips, LED pattern encoding and the reward-sensor calibration."""

from __future__ import annotations

import json
import random
from pathlib import Path

import pytest

from pbhw.calibration.calibration_file import write_calibration
from pbhw.drivers import board_protocol as bp
from pbhw.drivers.board_calibration import (
    BreakerCalibration,
    BreakerState,
    default_sim_calibration,
    default_sim_fit_errors_rad,
    flex_volts,
    load_reward_calibration,
    pot_volts,
    volts_to_counts,
)
from pbhw.drivers.board_clock_sync import ClockSync
from pbhw.drivers.board_session import led_config_payload
from pbhw.errors import CalibrationError, InvalidCommandError
from pbhw.interfaces import LedPattern


@pytest.mark.parametrize("drift_ppm", [-120.0, 0.0, 35.0, 800.0])
def test_offset_and_drift_from_fastest_round_trips(drift_ppm: float) -> None:
    rng = random.Random(1)
    offset0 = 12.5  # board - host at host time 0 [s]
    sync = ClockSync()

    def board(t_host: float) -> float:
        return t_host + offset0 + drift_ppm * 1e-6 * t_host

    for i in range(400):  # 100 s of requests every 0.25 s, with heavy-tailed asymmetric delays
        T0 = 100.0 + i * 0.25
        up = 0.0008 + rng.expovariate(1 / 0.002)
        down = 0.0015 + rng.expovariate(1 / 0.004)
        t_rx = board(T0 + up)
        t_tx = t_rx + 0.0001
        T3 = T0 + up + 0.0001 + down
        sync.add(T0, T3, t_rx, t_tx)
    est = sync.estimate()
    assert est is not None
    assert est.drift_ppm == pytest.approx(drift_ppm, abs=5.0)
    for t in (150.0, 200.0):
        # a fixed asymmetry (0.8 ms up, 1.5 ms down) biases the offset by (up - down) / 2
        assert est.host_to_board(t) - board(t) == pytest.approx(-0.00035, abs=3e-4)
        assert est.board_to_host(est.host_to_board(t)) == pytest.approx(t, abs=1e-9)
    assert 0.0023 <= est.min_delay_s < 0.003  # the 2.3 ms floor plus the luckiest tail


def test_clock_sync_rejects_inconsistent_round_trips() -> None:
    sync = ClockSync()
    assert sync.add(1.0, 0.9, 5.0, 5.0) is None  # received before sent
    assert sync.add(1.0, 1.001, 5.0, 5.1) is None  # board took longer than the round trip
    assert sync.estimate() is None
    sync.add(1.0, 1.002, 11.0005, 11.0006)
    est = sync.estimate()
    assert est is not None and est.drift_ppm == 0.0 and est.offset_s == pytest.approx(10.0, abs=1e-3)


def test_led_pattern_payload() -> None:
    p = led_config_payload(LedPattern(period_s=0.06, duty=0.25, pseudo_random=True, seed=7))
    assert bp._LAYOUT[bp.MsgType.LED_CONFIG].unpack(p) == (bp.LED_PRBS, 15000, 45000, 15000, 7)
    assert bp._LAYOUT[bp.MsgType.LED_CONFIG].unpack(led_config_payload(None))[0] == bp.LED_OFF
    with pytest.raises(InvalidCommandError):
        led_config_payload(LedPattern(period_s=0.001))


def test_default_calibration_inverts_the_sim_models() -> None:
    cal = default_sim_calibration()
    errs = default_sim_fit_errors_rad()
    assert errs["cap"] < 1e-3 and errs["dial"] < 1e-9
    for a in (0.0, 0.3, 1.2, 2.5):
        assert cal.cap(volts_to_counts(flex_volts(a))) == pytest.approx(a, abs=1e-3)
    for a in (0.0, 1.0, 4.7):
        assert cal.dial(volts_to_counts(pot_volts(a))) == pytest.approx(a, abs=1e-9)
    # the datasheet's transfer: 4096 counts per Vref, the largest reading 4092 is 4.995 V
    assert cal.volts(4096) == pytest.approx(5.0) and cal.volts(4092) == pytest.approx(4.9951171875)


def test_calibration_file_round_trip_and_checks(tmp_path: Path) -> None:
    cal = default_sim_calibration()
    path = write_calibration(tmp_path / "board.json", cal.to_file("board", "sim", "sim_sensor_models"))
    back = load_reward_calibration(path, device="board", rig="sim")
    assert back.cap == cal.cap and back.dial == cal.dial and back.breaker == cal.breaker
    with pytest.raises(CalibrationError, match="not 'other'"):
        load_reward_calibration(path, device="other")
    data = json.loads(path.read_text())
    data["values"]["breaker"]["off_threshold_V"] = 4.0
    path.write_text(json.dumps(data))
    with pytest.raises(CalibrationError, match="off_threshold_V < on_threshold_V"):
        load_reward_calibration(path)
    data["values"]["schema"] = "pbhw-reward-sensors/0"
    path.write_text(json.dumps(data))
    with pytest.raises(CalibrationError, match="schema"):
        load_reward_calibration(path)


def test_breaker_state_hysteresis_and_debounce() -> None:
    b = BreakerState(BreakerCalibration(on_threshold_V=3.0, off_threshold_V=2.0, debounce_samples=3))
    seq = [4.0, 4.0, 4.0, 2.5, 1.0, 4.0, 1.0, 1.0, 1.0, 2.5, 3.5]
    assert [b.update(v) for v in seq] == [False, False, True, True, True, True, True, True, False, False, False]
