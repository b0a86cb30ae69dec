"""SerialSensorBoard against the real firmware in simavr, over the harness's pty: handshake,
readings, clock estimate, corrupted bytes, a cable pull, a board reset, a stalled link, and a
protocol version mismatch."""

from __future__ import annotations

import itertools
import signal
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from pbsim_harness import FirmwareBuild, Harness, start_harness

from pbhw.drivers import board_protocol as bp
from pbhw.drivers.board_calibration import default_sim_calibration
from pbhw.drivers.sensor_board_serial import SerialSensorBoard
from pbhw.errors import StaleDataError
from pbhw.interfaces import LedPattern

MV = {0: 2000, 1: 2500, 2: 4500}  # flex, pot, breaker [mV]
SCRIPT = "".join(f"0 {ch} {mv}\n" for ch, mv in MV.items()) + "2000 2 500\n"  # breaker off at 2 s


def ideal_counts(mv: float) -> float:
    """The harness's ADC follows the datasheet (code = Vin * 1024 / Vref), so 16 conversions give
    mV * 4096 / 5000 counts."""
    return mv * 4096 / 5000


def wait_until(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def start(fw: FirmwareBuild, tmp_path: Path, harnesses: list[Harness], **kw: object) -> Harness:
    h = start_harness(fw.pbsim, kw.pop("elf", fw.elf), tmp_path / "board.pty", SCRIPT, tmp_path, **kw)  # type: ignore[arg-type]
    harnesses.append(h)
    return h


def test_handshake_readings_and_clock(firmware_build: FirmwareBuild, tmp_path: Path, harnesses: list[Harness]) -> None:
    h = start(firmware_build, tmp_path, harnesses)
    board = SerialSensorBoard(str(h.link), led_pattern=LedPattern(period_s=0.02, duty=0.5))
    with board:
        info = board.info()
        assert (info.protocol_version, info.board_id, info.firmware_version) == (1, "PBSB0001", "1.0.0")
        wait_until(lambda: board.health().counters["samples"] >= 300, 10, "300 samples")
        est = board.clock_estimate()
        health = board.health()
        samples = board.drain_rewards()
        raw = board.drain_raw()
        edges = board.led_edges()
    lag_s = h.stop_lag_s()
    assert health.ok, health
    c = health.counters
    assert (c["crc_errors"], c["framing_errors"], c["lost_frames"], c["samples_lost"]) == (0, 0, 0, 0), c
    assert [s.seq for s in samples] == list(range(len(samples)))
    # readings within 1 LSB (12 bit) of the injected voltages
    for r in raw:
        assert abs(r.flex - ideal_counts(MV[0])) <= 1.0 and abs(r.pot - ideal_counts(MV[1])) <= 1.0, r
    cal = default_sim_calibration()
    lsb_cap = abs(cal.cap(1500) - cal.cap(1501))
    for s, r in zip(samples, raw, strict=True):
        assert s.cap_angle_rad == pytest.approx(cal.cap(ideal_counts(MV[0])), abs=lsb_cap)
        assert s.dial_angle_rad == pytest.approx(cal.dial(ideal_counts(MV[1])), abs=2e-3)
        assert s.breaker_on == r.breaker_on  # host Schmitt trigger agrees with the firmware's
        assert s.breaker_volts == pytest.approx(4.5 if s.time < 1.99 else 0.5, abs=0.01) or 1.99 <= s.time <= 2.01
    assert samples[0].breaker_on is False and any(s.breaker_on for s in samples)
    assert not samples[-1].breaker_on  # off again after the 2 s step
    # clock: the harness paces simulated time to CLOCK_MONOTONIC from clock0_s (the host's
    # clock), to within its reported lag (it may fall behind when the machine is busy)
    assert est is not None and est.n_samples >= 10
    true_offset = -h.clock0_s
    assert abs(est.offset_s - true_offset) < 2e-3 + lag_s, (est, true_offset, lag_s)
    # 3 s of a paced simulation (exact drift: test_board_clock_sync); falling behind by lag_s
    # within those 3 s reads as up to lag_s / 3 s of extra drift.
    assert abs(est.drift_ppm) < 5000 + 1e6 * lag_s / 3.0, (est, lag_s)
    assert est.min_delay_s < 5e-3, est
    latency = sorted(s.host_time - est.board_to_host(s.time) for s in samples)
    assert latency[0] > -2e-3 - lag_s, latency[:3]  # no sample arrives before it was taken
    assert latency[len(latency) // 2] < 0.01, latency  # and typically within 10 ms
    assert len(edges) > 50 and all(b.seq == a.seq + 1 and b.on != a.on for a, b in itertools.pairwise(edges))
    assert all(b.time - a.time == pytest.approx(0.01, abs=1e-6) for a, b in itertools.pairwise(edges))


def test_corrupted_bytes_drop_only_damaged_frames(
    firmware_build: FirmwareBuild, tmp_path: Path, harnesses: list[Harness]
) -> None:
    h = start(firmware_build, tmp_path, harnesses, realtime=False, extra=["-c", "10000", "-d", "20"])
    board = SerialSensorBoard(str(h.link), missed_heartbeats=5)
    with board:
        wait_until(lambda: h.proc.poll() is not None, 60, "the 20 s simulation to end")
        health = board.health()
        raw = board.drain_raw()
    h.stop()
    c = health.counters
    corrupted, tx = h.counter("corrupted"), h.counter("tx")
    assert 0.007 < corrupted / tx < 0.013, (corrupted, tx)
    rejected = c["crc_errors"] + c["framing_errors"] + c["value_errors"]
    assert rejected > 0 and c["frames"] > 0
    # each corrupted byte damages at most two frames (a corrupted delimiter joins two), and
    # every frame the sequence numbers say is missing was damaged: nothing else is lost
    assert c["lost_frames"] <= 2 * corrupted, (c, corrupted)
    assert rejected <= c["lost_frames"] + 2 * corrupted
    assert c["board_tx_dropped"] == 0
    # A corrupted frame is accepted only where the CRC missed it (about 2^-16 per frame
    # corrupted beyond its guarantee, PROTOCOL.md "Error detection") and the length and value
    # checks did too: far below one per run, so at most one sample may carry other counts.
    off = [r for r in raw if abs(r.flex - ideal_counts(MV[0])) > 1.0 or abs(r.pot - ideal_counts(MV[1])) > 1.0]
    assert len(off) <= 1, off
    frame_ok = c["frames"] / (c["frames"] + c["lost_frames"])
    assert frame_ok > 0.7, c  # ~23-byte frames at 1 % byte errors: ~80 % intact
    assert len(raw) > 0.7 * 1800
    assert c["sessions"] == 1 and c["link_dead"] == 0, c


def test_cable_pull_reconnects_and_marks_stale(
    firmware_build: FirmwareBuild, tmp_path: Path, harnesses: list[Harness]
) -> None:
    h = start(firmware_build, tmp_path, harnesses, extra=["-P", "400"])
    board = SerialSensorBoard(str(h.link))
    with board:
        wait_until(lambda: board.health().counters["samples"] >= 50, 10, "samples")
        board.read_reward()
        h.pull_cable()
        wait_until(lambda: not board.session_up, 3, "the pull to be noticed")
        with pytest.raises(StaleDataError):
            board.read_reward()
        assert not board.health().ok
        wait_until(lambda: board.session_up, 5, "reconnection")
        wait_until(lambda: board.health().ok, 2, "fresh samples")
        before = board.health().counters["samples"]
        wait_until(lambda: board.health().counters["samples"] >= before + 30, 3, "streaming again")
        s = board.read_reward()
        c = board.health().counters
        samples = board.drain_rewards()
        outages = board.outages()
    assert len(h.ptys) == 2  # the harness opened a new pty behind the same link
    assert c["board_resets"] == 0 and c["sessions"] == 2 and c["disconnects"] == 1, c
    assert c["samples_lost"] >= 30, c  # 0.4 s of samples sent while the cable was out
    seqs = [x.seq for x in samples]
    assert seqs == sorted(seqs) and s.seq == seqs[-1]
    assert len(outages) == 1 and outages[0].end_s is not None
    assert 0.3 < outages[0].end_s - outages[0].start_s < 2.0, outages


def test_board_reset_reconnects(firmware_build: FirmwareBuild, tmp_path: Path, harnesses: list[Harness]) -> None:
    h = start(firmware_build, tmp_path, harnesses)
    board = SerialSensorBoard(str(h.link))
    with board:
        wait_until(lambda: board.health().counters["samples"] >= 50, 10, "samples")
        h.stop()  # power cycle: the harness (and its pty) goes away, a new board boots
        wait_until(lambda: not board.session_up, 3, "the loss to be noticed")
        with pytest.raises(StaleDataError):
            board.read_reward()
        h2 = start(firmware_build, tmp_path, harnesses)
        wait_until(lambda: board.session_up, 5, "reconnection")
        wait_until(lambda: board.health().ok, 2, "fresh samples")
        wait_until(lambda: (e := board.clock_estimate()) is not None and e.n_samples >= 5, 2, "new time sync")
        c = board.health().counters
        samples = board.drain_rewards()
        est = board.clock_estimate()
    lag_s = h2.stop_lag_s()
    assert c["board_resets"] == 1 and c["sessions"] == 2, c
    seqs = [x.seq for x in samples]
    assert seqs == sorted(set(seqs)), "sample seq continues across the reset"
    # The new board's clock, to within how far the paced simulation fell behind the host's
    # (a CI run saw 6.6 ms against a fixed 5 ms bound).
    assert est is not None and abs(est.offset_s + h2.clock0_s) < 5e-3 + lag_s, (est, lag_s)


def test_stalled_link_is_declared_dead(firmware_build: FirmwareBuild, tmp_path: Path, harnesses: list[Harness]) -> None:
    h = start(firmware_build, tmp_path, harnesses)
    board = SerialSensorBoard(str(h.link), missed_heartbeats=2)
    with board:
        wait_until(lambda: board.health().counters["heartbeats"] >= 1, 10, "a heartbeat")
        h.proc.send_signal(signal.SIGSTOP)  # the board stops talking; the port stays open
        try:
            wait_until(lambda: board.health().counters["link_dead"] == 1, 4, "the link to be declared dead")
            with pytest.raises(StaleDataError):
                board.read_reward()
        finally:
            h.proc.send_signal(signal.SIGCONT)
        wait_until(lambda: board.session_up and board.health().ok, 6, "recovery")


def test_version_mismatch_is_explicit(firmware_build: FirmwareBuild, tmp_path: Path, harnesses: list[Harness]) -> None:
    h = start(firmware_build, tmp_path, harnesses, elf=firmware_build.elf_v2)
    board = SerialSensorBoard(str(h.link))
    with pytest.raises(bp.BoardVersionError, match="speaks protocol version 2, this host speaks 1") as exc:
        board.connect()
    assert (exc.value.board_version, exc.value.host_version) == (2, 1)
    assert not board.is_connected
