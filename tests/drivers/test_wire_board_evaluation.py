"""The sim rig with ``[board] transport = "wire"``: the real serial driver on the wire-level
board mock, a board reset and a cable pull injected on the simulation clock, during direct
reads and during a sim evaluation.

Truth: the fault windows come from the config, the readings are checked against the world's
own joint angle, and the driver's outages against the windows. The firmware's C protocol code
is used where gcc and make are installed (apt-get install gcc make), the Python codec (held
byte-for-byte equal to it by tests/drivers/test_board_protocol.py) where not; nothing skips.
"""

from __future__ import annotations

import dataclasses
import re
import shutil
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import pytest

from pbhw.drivers.sensor_board_serial import SerialSensorBoard
from pbhw.errors import ConfigError, DeviceTimeoutError, StaleDataError
from pbhw.evaluation.protocol import ProtocolConfig
from pbhw.evaluation.runner import make_config, parse_fault, run_evaluation
from pbhw.evaluation.trial_log import read_trial
from pbhw.interfaces import LedPattern
from pbhw.rig import Rig, open_rig, resolve_config
from pbhw.rig_config import FaultConfig, RigConfig, default_config_path
from pbhw.samples import LedEdge, RewardSample
from pbhw.sensing.led_sync import ClockMap, FrameLabel, LabelledFrame, LedSync
from pbhw.sim.mock_camera import MockRgbCamera
from pbhw.sim.wire_board_rig import WireBoardBackend

CODEC = "c" if shutil.which("gcc") and shutil.which("make") else "python"


def wire_config(*faults: FaultConfig) -> RigConfig:
    base = resolve_config("sim")
    board = dataclasses.replace(base.board, transport="wire", wire_codec=CODEC)
    return base.replace(board=board, faults=faults)


def _hold_and_read(rig: Rig, until_s: float) -> Iterator[tuple[float, RewardSample | None]]:
    """Hold the arm tick by tick until ``until_s`` [s] of sim time, reading the reward at the
    trial runner's rate (every 10 ticks): (time, the reading or None when it was stale)."""
    tick = 0
    while rig.clock.now() < until_s:
        state = rig.arm.read_state()
        rig.arm.write_torque(state.tau_J_d)
        tick += 1
        if tick % 10 == 0:
            try:
                yield state.time, rig.board.read_reward()
            except StaleDataError:
                yield state.time, None


def test_readings_stale_during_the_outages_and_fresh_after() -> None:
    pull = FaultConfig(device="board", kind="cable_pull", start_s=0.2, duration_s=0.2)
    reset = FaultConfig(device="board", kind="board_reset", start_s=1.0, duration_s=0.2)
    reads: list[tuple[float, bool]] = []
    with open_rig(config=wire_config(pull, reset)) as rig:
        board, world = rig.board, rig.world
        assert isinstance(board, SerialSensorBoard) and world is not None
        (backend,) = rig.backends
        assert isinstance(backend, WireBoardBackend)
        for t_s, s in _hold_and_read(rig, 1.8):
            reads.append((t_s, s is not None))
            if s is not None:
                assert s.cap_angle_rad == pytest.approx(world.object_angle_rad(), abs=5e-3)
        counters = board.health().counters
        outages = board.outages()
        applied = backend.faults.applied
    # The fault edges were applied at the first tick of each window edge.
    assert [(round(t, 3), what.split()[1]) for t, what in applied] == [
        (0.2, "pulled"), (0.4, "plugged"), (1.0, "powered"), (1.2, "powered")
    ]  # fmt: skip

    # The board and the pty run in real time, not in lockstep with the world: on a loaded machine
    # the driver's thread can be starved for tens of ms, which makes an odd read stale outside a
    # window, or delivers a sample taken before a power-off late, inside one. So: while the cable
    # is out nothing can arrive and every read is stale (after the 3-period staleness limit);
    # while the board is off, nearly every read; shortly after each window, nearly every read is
    # fresh again.
    def window(lo: float, hi: float) -> list[bool]:
        oks = [ok for t, ok in reads if lo <= t < hi]
        assert len(oks) >= 10, (lo, hi, oks)
        return oks

    assert not any(window(pull.start_s + 0.035, pull.start_s + pull.duration_s))
    assert sum(window(reset.start_s + 0.035, reset.start_s + reset.duration_s)) <= 2
    for lo, hi in ((0.8, 1.0), (1.6, 1.8)):
        after = window(lo, hi)
        assert sum(after) >= 0.8 * len(after), (lo, after)
    # The driver reconnected by itself: three sessions, one board reset, both outages closed,
    # each starting near its window's start (the last sample received before it) and ending
    # after the window.
    assert counters["sessions"] == 3 and counters["disconnects"] == 2 and counters["board_resets"] == 1, counters
    # A clean pty: no damaged frames; the reset's restarted sequence is not counted as lost frames.
    assert counters["crc_errors"] == counters["lost_frames"] == 0 and counters["sequence_restarts"] == 1, counters
    assert len(outages) == 2, outages
    for o, w in zip(outages, (pull, reset), strict=True):
        assert o.end_s is not None and w.start_s - 0.25 <= o.start_s < w.start_s + w.duration_s, (o, w)
        assert o.end_s >= w.start_s + w.duration_s, (o, w)
    assert outages[0].start_s <= pull.start_s + 0.01  # nothing is received once the pty is gone
    assert "link failed" in outages[0].reason and "board reset" in outages[1].reason


def test_serial_garbage_is_rejected_and_counted_and_the_line_recovers() -> None:
    # Inside the garbage window a fifth of the bytes the board sends have a bit flipped: frames
    # fail their CRC or framing (counted, dropped), no corrupted reading is delivered, and after
    # the window the readings are fresh and right again.
    noise = FaultConfig(device="board", kind="garbage", start_s=0.3, duration_s=0.3, probability=0.2)
    fresh_after = 0
    with open_rig(config=wire_config(noise)) as rig:
        board, world = rig.board, rig.world
        assert isinstance(board, SerialSensorBoard) and world is not None
        (backend,) = rig.backends
        assert isinstance(backend, WireBoardBackend)
        for t_s, s in _hold_and_read(rig, 1.2):
            if s is not None:
                assert s.cap_angle_rad == pytest.approx(world.object_angle_rad(), abs=5e-3)
                fresh_after += t_s > 0.8
        counters = board.health().counters
        applied = backend.faults.applied
    assert [(round(t, 3), what.split(":")[0]) for t, what in applied] == [(0.3, "line noise"), (0.6, "line clean")]
    # About 30 samples are sent in the window, and a 20 % byte error rate damages nearly all.
    assert counters["crc_errors"] + counters["framing_errors"] >= 20, counters
    assert counters["lost_frames"] >= 20 and counters["samples_lost"] >= 20, counters
    assert fresh_after >= 30


def test_led_pattern_set_while_the_board_is_off_is_applied_after_it_boots() -> None:
    with open_rig(config=wire_config()) as rig:
        board = rig.board
        (backend,) = rig.backends
        assert isinstance(board, SerialSensorBoard) and isinstance(backend, WireBoardBackend)
        backend.mock.power_off()
        with pytest.raises(DeviceTimeoutError, match="LED_CONFIG"):
            board.set_led_pattern(LedPattern(period_s=0.04))
        assert board.led_edges() == []
        backend.mock.power_on()
        edges: list[LedEdge] = []
        deadline = time.monotonic() + 10.0
        while len(edges) < 4 and time.monotonic() < deadline:  # the board runs on simulation time
            state = rig.arm.read_state()
            rig.arm.write_torque(state.tau_J_d)
            edges += board.led_edges()
        assert len(edges) >= 4 and board.health().counters["board_resets"] == 1, edges
        assert [e.on for e in edges[:4]] == [True, False, True, False]  # LED on first, as configured


def test_the_boards_led_lights_the_world_and_its_edges_label_the_frames() -> None:
    # Truth: the finger camera's own record of the LED light in each exposure; labels: the
    # board's edge reports (pseudo-random pattern) through the driver and LedSync, with the
    # board clock's known map to simulation time (it boots at 0 s and runs drift_ppm fast).
    # The reports reach the driver a few ticks after the edge (not in lockstep), so frames are
    # labelled at the end, once every report in their exposure has arrived. (The sensing
    # pipeline estimates the map from the reports' receipt times instead, which a starved
    # driver thread on a loaded machine skews.)
    config = wire_config()
    with open_rig(config=config) as rig:
        board, camera = rig.board, rig.finger_camera
        assert isinstance(camera, MockRgbCamera)
        board.set_led_pattern(LedPattern(period_s=0.1, pseudo_random=True, seed=7))
        sync = LedSync(clock_map=ClockMap(offset_s=0.0, drift_ppm=config.board.clock_drift_ppm))
        while rig.clock.now() < 1.6:
            state = rig.arm.read_state()
            rig.arm.write_torque(state.tau_J_d)
            frame = camera.latest()
            if frame is not None and frame.time < 1.5:
                sync.add_frame(frame)
            sync.add_edges(board.led_edges())
        labels: list[LabelledFrame] = sync.pop_labelled(1.5)
        truth = {lf.seq: camera.led_on_fraction(lf.seq) for lf in labels}
        switches = rig.backends[0].health().counters["led_switches"]
    sure = [lf for lf in labels if lf.label in (FrameLabel.ON, FrameLabel.OFF)]
    wrong = [(lf.seq, lf.label, truth[lf.seq]) for lf in sure if truth[lf.seq] != (lf.label is FrameLabel.ON)]
    assert switches >= 20  # 50-75 ms halves for 1.6 s
    why = Counter(f"{lf.label.value}: {lf.reason}" for lf in labels)
    assert len(sure) >= 30 and {lf.label for lf in sure} == {FrameLabel.ON, FrameLabel.OFF}, why
    assert not wrong, wrong


def test_wire_faults_need_the_wire_transport() -> None:
    base = resolve_config("sim")
    with pytest.raises(ConfigError, match='transport = "wire"'):
        open_rig(config=base.replace(faults=(FaultConfig(device="board", kind="cable_pull"),)))
    with pytest.raises(ConfigError, match=r"board\.transport"):
        base.replace(board=dataclasses.replace(base.board, transport="usb"))
    with pytest.raises(ConfigError, match="whole rate"):
        base.replace(board=dataclasses.replace(base.board, transport="wire", sample_rate_Hz=250.0))
    with pytest.raises(ConfigError, match="valid kinds"):
        open_rig(config=wire_config(FaultConfig(device="board", kind="drop")))


FAST = ProtocolConfig(
    time_limit_s=2.0, success_hold_s=0.2, move_speed_m_s=0.6, min_move_s=0.3, settle_s=0.05, retract_s=0.1,
    retract_m=0.01,
)  # fmt: skip


def test_evaluation_survives_a_board_reset_and_a_cable_pull(tmp_path: Path) -> None:
    rig_file = tmp_path / "sim_wire.toml"
    text = default_config_path("sim").read_text()
    rig_file.write_text(text.replace("[board]", f'[board]\ntransport = "wire"\nwire_codec = "{CODEC}"', 1))
    # Trial 0: the board is off for 0.3 s (shorter than stale_reward_s: waited out); trial 1:
    # the cable is out for 3 s (longer: a sensor fault); trial 2: no fault. Both start inside
    # the policy phase (it starts at 1.0-1.3 s with these starts and speeds).
    faults = (parse_fault("0:board:board_reset:1.5:0.3"), parse_fault("1:board:cable_pull:1.5:3.0"))
    config = make_config(rig=str(rig_file), methods=["scripted"], trials=3, seed=3, protocol=FAST, faults=faults)
    summary = run_evaluation(config, tmp_path / "run", workers=1, quiet=True, plots=False)
    (row,) = summary.rows
    assert row["trials"] == 3 and summary.ran == 3
    logs = [read_trial(tmp_path / f"run/trials/open_cap/scripted/all/trial_00{i}.h5") for i in range(3)]
    attrs = [log["attrs"] for log in logs]
    events = [[(t, k, d) for t, k, d in log["events"]] for log in logs]
    kinds = [[k for _, k, _ in ev] for ev in events]
    for i in range(3):
        policy_t = next(t for t, k, _ in events[i] if k == "phase:policy")
        assert policy_t < 1.5, (i, policy_t)  # the faults hit the policy phase
    # Trial 0: readings went stale at the power-off, came back after the boot; the trial went on.
    # (The board is not in lockstep: an odd stale read elsewhere is possible, and tolerated.)
    errors = [(t, d) for t, k, d in events[0] if k == "reward:error" and 1.5 <= t <= 1.8]
    assert errors and "StaleDataError" in errors[0][1], events[0]
    assert any(k == "reward:restored" and t >= 1.8 for t, k, _ in events[0]), events[0]
    assert attrs[0]["cause"] != "sensor_fault", attrs[0]
    c0 = attrs[0]["board_counters"]
    assert c0["board_resets"] == 1 and c0["sessions"] == 2, c0
    (outage,) = [(t, d) for t, k, d in events[0] if k == "board:outage"]
    assert 1.25 <= outage[0] < 1.8 and "board reset" in outage[1], outage
    assert float(re.search(r"readings back at ([0-9.]+) s", outage[1])[1]) >= 1.8, outage  # type: ignore[index]
    # Trial 1: readings missing beyond the limit: a sensor fault, with the cause in the results.
    assert attrs[1]["cause"] == "sensor_fault" and "readings missing" in attrs[1]["cause_detail"], attrs[1]
    assert "fail:sensor_fault" in kinds[1] and "board:reconnecting" in kinds[1] and "phase:retract" in kinds[1]
    c1 = attrs[1]["board_counters"]
    assert c1["disconnects"] == 1 and c1["board_resets"] == 0, c1
    (outage,) = [(t, d) for t, k, d in events[1] if k == "board:outage"]
    assert 1.25 <= outage[0] <= 1.51 and "link failed" in outage[1], outage
    # Trial 2 ran normally: one session throughout, no outage, a regular outcome.
    c2 = attrs[2]["board_counters"]
    assert attrs[2]["cause"] in ("", "timeout") and "board:outage" not in kinds[2], (attrs[2], kinds[2])
    assert c2["sessions"] == 1 and c2["disconnects"] == 0 and c2["samples"] > 100, c2
    # Every trial is accounted for in the results.
    assert sum(row["failures"].values()) + row["successes"] == 3, row
    assert (tmp_path / "run/results.json").exists()
