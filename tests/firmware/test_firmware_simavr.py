"""Firmware in the loop: the real AVR ELF in simavr (firmware/simavr/pbsim.c), driven over its
pty with the host protocol codec. Checks the sample rate, ADC accuracy, breaker debounce and
LED edge timing against simulated time."""

from __future__ import annotations

import dataclasses
import itertools
import statistics
import subprocess
import time
from pathlib import Path

import pytest
from pbsim_harness import FirmwareBuild

from pbhw.drivers import board_protocol as bp


@pytest.fixture(scope="module")
def built(firmware_build: FirmwareBuild) -> tuple[Path, Path]:
    """The firmware ELF and the simavr harness (built by conftest's firmware_build)."""
    return firmware_build.elf, firmware_build.pbsim


class Board:
    """A minimal protocol session over the harness pty."""

    def __init__(self, port: str) -> None:
        import serial

        self.ser = serial.Serial(port, 115200, timeout=0.05)
        self.parser = bp.StreamParser()
        self.session_start = bp.ParserStats()
        self.seq = 0
        self.messages: list[bp.Message] = []

    def send(self, t: int, payload: bytes = b"") -> None:
        self.ser.write(bp.encode_frame(t, self.seq, payload))
        self.seq = (self.seq + 1) & 0xFFFF

    def poll(self) -> list[bp.Message]:
        new = []
        for f in self.parser.feed(self.ser.read(4096)):
            m = bp.decode_message(f)
            if m is not None:
                new.append(m)
        self.messages += new
        return new

    def wait_for(self, kind: type, timeout: float = 5.0) -> bp.Message:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for m in self.poll():
                if isinstance(m, kind):
                    return m
        raise AssertionError(f"no {kind.__name__} within {timeout} s")


def _run(built: tuple[Path, Path], tmp_path: Path, script: str, until_us: int, led: bytes):
    elf, pbsim = built
    (tmp_path / "script.txt").write_text(script)
    ledlog = tmp_path / "led.log"
    proc = subprocess.Popen(
        [pbsim, "-r", "-s", tmp_path / "script.txt", "-l", ledlog, elf],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        line = ""
        for _ in range(20):  # simavr prints "Loaded ..." lines first
            line = proc.stdout.readline()
            if line.startswith("PTY ") or not line:
                break
        assert line.startswith("PTY "), f"harness did not report its pty: {line!r}"
        board = Board(line.split()[1])
        # The host starts the session and repeats HELLO until the board answers: bytes sent
        # while the firmware is still booting (or simavr is starting under load) are lost.
        info = None
        for _ in range(40):
            board.send(bp.MsgType.HELLO, bytes([bp.PROTOCOL_VERSION]))
            try:
                info = board.wait_for(bp.Info, timeout=0.5)
                break
            except AssertionError:
                continue
        assert isinstance(info, bp.Info), "the board never answered HELLO within 20 s"
        # The session starts at the handshake: the board's boot log may have been cut when
        # the host opened the pty (as after an Arduino's DTR reset), so count from here.
        board.session_start = dataclasses.replace(board.parser.stats, by_reason=dict(board.parser.stats.by_reason))
        board.send(bp.MsgType.LED_CONFIG, led)
        assert board.wait_for(bp.Ack).result == 0
        board.send(bp.MsgType.START, bp.pack(bp.MsgType.START, 100))
        deadline = time.monotonic() + until_us / 1e6 + 20
        while time.monotonic() < deadline:
            board.poll()
            samples = [m for m in board.messages if isinstance(m, bp.Sample)]
            if samples and samples[-1].board_us >= until_us:
                break
        else:
            raise AssertionError("simulation did not reach the end time")
        board.ser.close()
    finally:
        proc.terminate()
        try:
            _, err = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate()
    return info, board, ledlog.read_text().split("\n"), err


def test_firmware_in_simavr(built: tuple[Path, Path], tmp_path: Path) -> None:
    v_flex, v_pot = 1000, 2500
    script = f"0 0 {v_flex}\n0 1 {v_pot}\n0 2 1000\n1000 2 4000\n1500 2 500\n2000 2 4000\n2500 2 2500\n"
    on_us, off_us = 5000, 7000
    led = bp.pack(bp.MsgType.LED_CONFIG, bp.LED_FIXED, on_us, off_us, 0, 1)
    info, board, led_lines, err = _run(built, tmp_path, script, 3_000_000, led)

    assert info.protocol_version == 1 and info.board_id == "PBSB0001"
    st, st0 = board.parser.stats, board.session_start
    errors = (st.crc_errors - st0.crc_errors, st.framing_errors - st0.framing_errors, st.lost_frames - st0.lost_frames)
    assert errors == (0, 0, 0), (st0, st, err)

    samples = [m for m in board.messages if isinstance(m, bp.Sample)]
    assert [s.counter for s in samples] == list(range(len(samples)))
    t = [s.board_us for s in samples]
    rate = (len(t) - 1) / ((t[-1] - t[0]) * 1e-6)
    assert abs(rate - 100.0) <= 1.0, rate
    assert max(b - a for a, b in itertools.pairwise(t)) == min(b - a for a, b in itertools.pairwise(t)) == 10000

    # simavr's ADC: ADC10 = mV * 1023 / 5000, so the 12-bit ideal is mV * 4092 / 5000
    def ideal(mv: float) -> float:
        return mv * 4092 / 5000

    for s in samples:
        assert abs(s.flex - ideal(v_flex)) <= 1.0, s
        assert abs(s.pot - ideal(v_pot)) <= 1.0, s
    steady = [s for s in samples if 1_100_000 <= s.board_us < 1_450_000]
    assert steady and all(abs(s.breaker - ideal(4000)) <= 1.0 for s in steady)

    flips = [(a.board_us, b.breaker_on) for a, b in itertools.pairwise(samples) if a.breaker_on != b.breaker_on]
    # steps at 1.0 s (on), 1.5 s (off), 2.0 s (on); 2.5 s to 2.5 V stays inside the hysteresis band
    assert [on for _, on in flips] == [True, False, True], flips
    for (when, _), step in zip(flips, [1.0e6, 1.5e6, 2.0e6], strict=True):
        assert step < when <= step + 50_000  # 3-sample debounce, sim time vs board time offset < 1 ms

    edges = [m for m in board.messages if isinstance(m, bp.LedEdgeMsg)]
    assert len(edges) > 100
    assert edges[0].on
    for a, b in itertools.pairwise(edges):
        assert b.on != a.on
        assert b.board_us - a.board_us == (on_us if a.on else off_us)
    pin = {}
    for line in led_lines:
        if line.startswith("LED "):
            _, ns, v = line.split()
            pin.setdefault(int(v), []).append(int(ns) / 1000.0)
    sim_on = pin.get(1, [])
    # match each reported edge with the pin edge in simulated time
    sim_edges = sorted([(x, True) for x in pin.get(1, [])] + [(x, False) for x in pin.get(0, [])])
    while sim_edges and not sim_edges[0][1]:  # the pin's initial low level is not an edge
        sim_edges.pop(0)
    assert sim_on and len(sim_edges) >= len(edges)
    offsets = [se[0] - e.board_us for se, e in zip(sim_edges, edges, strict=False)]
    assert all(se[1] == e.on for se, e in zip(sim_edges, edges, strict=False))
    off0 = statistics.median(offsets)
    # the board clock starts when main() starts Timer1, after the C runtime's start-up
    assert 0 <= off0 < 1000, off0
    # The reported time is the compare time; the pin toggles when the compare ISR runs, which
    # is late only when another ISR holds the CPU. So no edge is early, most are within 2 µs,
    # and none waits longer than the longest other ISR: ADC_vect, 149 instruction words
    # (about 300 cycles run straight through, 19 µs at 16 MHz). Measured: 0-6.5 µs late in
    # 3 local runs, 13.9 µs once in CI (where a bound of 10 µs failed). How many edges meet
    # another ISR depends on the host's serial traffic: 87 % were within 2 µs in one CI run
    # (358 of 411, where a bound of 90 % failed), so the test asks for most, not nearly all.
    late = [o - off0 for o in offsets]
    assert min(late) >= -0.5, min(late)
    assert sum(d <= 2.0 for d in late) >= 0.5 * len(late), sorted(late)[-20:]
    assert max(late) <= 20.0, max(late)
