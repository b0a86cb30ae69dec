"""Firmware in the loop: the real AVR ELF in simavr (firmware/simavr/pbsim.c), driven over its
pty with the host protocol codec. Checks the sample rate (also at the maximum and across a START
or STOP that arrives mid-conversion), ADC accuracy, breaker debounce, the clock's origin and LED
edge timing against simulated time. Timing is judged by the board's own timestamps (simulated
time), never by the host's clock: the harness is paced to wall time on a shared machine."""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import random
import statistics
import subprocess
import time
from collections.abc import Iterator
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

        self.ser = serial.Serial(port, bp.BAUD_RATE, timeout=0.05)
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

    def next_of(self, kind: type, start: int, timeout: float = 5.0) -> int:
        """Index in ``messages`` of the first ``kind`` at or after ``start`` (polling for it)."""
        deadline = time.monotonic() + timeout
        while True:
            for i in range(start, len(self.messages)):
                if isinstance(self.messages[i], kind):
                    return i
            start = len(self.messages)
            if time.monotonic() > deadline:
                raise AssertionError(f"no {kind.__name__} within {timeout} s")
            self.poll()

    def wait_for(self, kind: type, timeout: float = 5.0) -> bp.Message:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for m in self.poll():
                if isinstance(m, kind):
                    return m
        raise AssertionError(f"no {kind.__name__} within {timeout} s")


@contextlib.contextmanager
def _session(built: tuple[Path, Path], tmp_path: Path, script: str) -> Iterator[tuple[bp.Info, Board, list[str]]]:
    """A running harness and a board session after the handshake; yields (info, board, the
    harness's stderr lines once it has stopped: read them after the with block)."""
    elf, pbsim = built
    (tmp_path / "script.txt").write_text(script)
    ledlog = tmp_path / "led.log"
    proc = subprocess.Popen(
        [pbsim, "-r", "-s", tmp_path / "script.txt", "-l", ledlog, elf],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    err: list[str] = []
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
        yield info, board, err
        board.ser.close()
    finally:
        proc.terminate()
        try:
            _, e = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, e = proc.communicate()
        err.append(e)


def _run(built: tuple[Path, Path], tmp_path: Path, script: str, until_us: int, led: bytes, span_us: int = 0):
    """Configure the LED, START at 100 Hz and stream until board time ``until_us`` (counted from
    reset, as the harness's script is) and at least ``span_us`` after the first sample: under
    load the handshake itself can take half a second of board time."""
    with _session(built, tmp_path, script) as (info, board, err):
        board.send(bp.MsgType.LED_CONFIG, led)
        assert board.wait_for(bp.Ack).result == 0
        board.send(bp.MsgType.START, bp.pack(bp.MsgType.START, 100))
        deadline = time.monotonic() + max(until_us, span_us) / 1e6 + 20
        while time.monotonic() < deadline:
            board.poll()
            samples = [m for m in board.messages if isinstance(m, bp.Sample)]
            if samples and samples[-1].board_us >= max(until_us, samples[0].board_us + span_us):
                break
        else:
            raise AssertionError("simulation did not reach the end time")
    return info, board, (tmp_path / "led.log").read_text().split("\n"), "".join(err)


def _stream_until(board: Board, until_us: int, timeout_s: float = 60.0) -> None:
    """Poll until a SAMPLE stamped at or after board time ``until_us`` has arrived."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for m in board.poll():
            if isinstance(m, bp.Sample) and m.board_us >= until_us:
                return
    raise AssertionError(f"no sample reached board time {until_us} us within {timeout_s} s")


def _last_status(board: Board, timeout_s: float = 5.0) -> bp.Status:
    """The next STATUS heartbeat (1 Hz)."""
    n = sum(isinstance(m, bp.Status) for m in board.messages)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        board.poll()
        st = [m for m in board.messages if isinstance(m, bp.Status)]
        if len(st) > n:
            return st[-1]
    raise AssertionError("no STATUS heartbeat")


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

    # the harness's ADC follows the datasheet (code = Vin * 1024 / Vref, rounded) with a dither
    # of one LSB, so 16 conversions give round(Vin * 4096 / Vref) to within 5/8 count
    def ideal(mv: float) -> float:
        return mv * 4096 / 5000

    for s in samples:
        assert abs(s.flex - ideal(v_flex)) <= 0.75, s
        assert abs(s.pot - ideal(v_pot)) <= 0.75, s
    steady = [s for s in samples if 1_100_000 <= s.board_us < 1_450_000]
    assert steady and all(abs(s.breaker - ideal(4000)) <= 0.75 for s in steady)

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
    offsets = _led_offsets_us(edges, led_lines)
    off0 = statistics.median(offsets)
    assert 0 <= off0 < 10, off0  # see test_board_clock_counts_from_reset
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


def _led_offsets_us(edges: list[bp.LedEdgeMsg], led_lines: list[str]) -> list[float]:
    """Simulated time of each LED pin edge (the harness's log) minus the board time reported for
    it [us], edge for edge."""
    pin: dict[int, list[float]] = {}
    for line in led_lines:
        if line.startswith("LED "):
            _, ns, v = line.split()
            pin.setdefault(int(v), []).append(int(ns) / 1000.0)
    # match each reported edge with the pin edge in simulated time
    sim_edges = sorted([(x, True) for x in pin.get(1, [])] + [(x, False) for x in pin.get(0, [])])
    while sim_edges and not sim_edges[0][1]:  # the pin's initial low level is not an edge
        sim_edges.pop(0)
    assert pin.get(1) and len(sim_edges) >= len(edges)
    assert all(se[1] == e.on for se, e in zip(sim_edges, edges, strict=False))
    return [se[0] - e.board_us for se, e in zip(sim_edges, edges, strict=False)]


def test_board_clock_counts_from_reset(built: tuple[Path, Path], tmp_path: Path) -> None:
    """Board time is us since reset (PROTOCOL.md): Timer1 starts 14 cycles after it (.init3),
    before the C runtime's start-up, which took about 290 us when main() started the timer. The
    pin toggles about 3 us after the compare (the ISR's entry), so the median offset of the pin's
    simulated time (the harness counts from reset) from the reported time is that latency plus
    under 1 us."""
    led = bp.pack(bp.MsgType.LED_CONFIG, bp.LED_FIXED, 5000, 7000, 0, 1)
    _info, board, led_lines, _err = _run(built, tmp_path, "0 0 1000\n", 0, led, span_us=300_000)
    edges = [m for m in board.messages if isinstance(m, bp.LedEdgeMsg)]
    assert len(edges) > 20
    off0 = statistics.median(_led_offsets_us(edges, led_lines))
    print(f"board clock origin: LED pin edges {off0:.2f} us after their reported board time (median)")
    assert 0 <= off0 < 10, off0


def _rate_run(built: tuple[Path, Path], tmp_path: Path, rate_hz: int, run_us: int) -> tuple[list[bp.Sample], bp.Status]:
    """START at ``rate_hz`` and stream for ``run_us`` of board time; the samples of the run and
    a STATUS heartbeat sent after it."""
    script = "0 0 1000\n0 1 2500\n0 2 4000\n"
    with _session(built, tmp_path, script) as (_info, board, _err):
        i0 = len(board.messages)
        board.send(bp.MsgType.START, bp.pack(bp.MsgType.START, rate_hz))
        i0 = board.next_of(bp.Ack, i0)
        ack = board.messages[i0]
        assert isinstance(ack, bp.Ack) and (ack.acked_type, ack.result) == (bp.MsgType.START, 0)
        first = board.messages[board.next_of(bp.Sample, i0)]
        assert isinstance(first, bp.Sample)
        _stream_until(board, first.board_us + run_us)
        status = _last_status(board)
        samples = [m for m in board.messages[i0:] if isinstance(m, bp.Sample)]
        st, st0 = board.parser.stats, board.session_start
        assert (st.crc_errors, st.lost_frames) == (st0.crc_errors, st0.lost_frames)
    return samples, status


@pytest.mark.parametrize("rate_hz", [200, 150])
def test_sample_rate_at_the_maximum(built: tuple[Path, Path], tmp_path: Path, rate_hz: int) -> None:
    """The documented maximum (200 Hz) and the fastest rate on the slow ADC clock (150 Hz) are
    met by the board's own timestamps: every instant converted, no ADC overrun."""
    samples, status = _rate_run(built, tmp_path, rate_hz, 2_000_000)
    period = round(1e6 / rate_hz)
    t = [s.board_us for s in samples]
    assert [s.counter for s in samples] == list(range(len(samples)))
    assert {b - a for a, b in itertools.pairwise(t)} == {period}, sorted({b - a for a, b in itertools.pairwise(t)})
    rate = (len(t) - 1) / ((t[-1] - t[0]) * 1e-6)
    assert rate == pytest.approx(1e6 / period, rel=1e-9), rate  # 150 Hz: 6667 us, 149.9925 Hz
    assert status.adc_overruns == 0, status
    assert all(abs(s.flex - 1000 * 4096 / 5000) <= 0.75 and abs(s.pot - 2500 * 4096 / 5000) <= 0.75 for s in samples)
    print(f"START {rate_hz} Hz: {len(t)} samples over {(t[-1] - t[0]) * 1e-6:.3f} s of board time = {rate:.3f} Hz, "
          f"period {period} us, ADC overruns {status.adc_overruns}")


def test_start_above_the_maximum_is_refused(built: tuple[Path, Path], tmp_path: Path) -> None:
    with _session(built, tmp_path, "0 0 1000\n") as (_info, board, _err):
        board.send(bp.MsgType.START, bp.pack(bp.MsgType.START, 201))
        assert board.wait_for(bp.Ack).result == 2  # bad value


def test_start_and_stop_mid_conversion(built: tuple[Path, Path], tmp_path: Path) -> None:
    """START (and STOP) abandon a sample under conversion: after START's ACK the first SAMPLE is
    counter 0 at START + 2 ms, then every period, and no sample of the old run follows the ACK;
    after STOP's ACK no sample follows at all. At 100 Hz a sample converts for about 5.5 ms of
    the 10 ms period, so about half the restarts land mid-conversion; the test asks for some.

    When the board handled START is read from a TIME_REQ sent just before it in one write: the
    TIME_RESP's rx time is the TIME_REQ's closing delimiter, and START's own closing delimiter
    follows len(START frame) bytes later (at the line rate, plus the harness's feeding)."""
    rate, period, conv_us = 100, 10_000, 5_500
    rng = random.Random()
    byte_us = 10e6 / bp.BAUD_RATE
    with _session(built, tmp_path, "0 0 1000\n0 1 2500\n0 2 4000\n") as (_info, board, _err):
        board.send(bp.MsgType.START, bp.pack(bp.MsgType.START, rate))
        board.wait_for(bp.Ack)
        board.wait_for(bp.Sample)
        runs = []  # (index of START's ACK in messages, handled-at estimate [board us])
        stops = []  # (index of STOP's ACK, index of the next START's ACK)
        cursor = len(board.messages)
        for k in range(24):
            time.sleep(rng.uniform(0.03, 0.06))
            if k % 4 == 3:  # STOP, then START again a while later
                board.send(bp.MsgType.STOP)
                cursor = board.next_of(bp.Ack, cursor)
                ack = board.messages[cursor]
                assert isinstance(ack, bp.Ack) and (ack.acked_type, ack.result) == (bp.MsgType.STOP, 0)
                stops.append(cursor)
                time.sleep(0.05)
            token = 1000 + k
            req = bp.encode_frame(bp.MsgType.TIME_REQ, board.seq, bp.pack(bp.MsgType.TIME_REQ, token))
            start = bp.encode_frame(bp.MsgType.START, (board.seq + 1) & 0xFFFF, bp.pack(bp.MsgType.START, rate))
            board.ser.write(req + start)
            board.seq = (board.seq + 2) & 0xFFFF
            i_resp = board.next_of(bp.TimeResp, cursor)
            resp = board.messages[i_resp]
            assert isinstance(resp, bp.TimeResp) and resp.token == token
            cursor = board.next_of(bp.Ack, i_resp)
            ack = board.messages[cursor]
            assert isinstance(ack, bp.Ack) and (ack.acked_type, ack.result) == (bp.MsgType.START, 0)
            runs.append((cursor, resp.rx_us + len(start) * byte_us))
            cursor += 1
        time.sleep(0.1)
        board.poll()
        status = _last_status(board)
    msgs = board.messages
    mid, firsts, phases = 0, [], []
    for n, (i_ack, handled_us) in enumerate(runs):
        end = runs[n + 1][0] if n + 1 < len(runs) else len(msgs)
        after = [m for m in msgs[i_ack:end] if isinstance(m, bp.Sample)]
        before = [m for m in msgs[: i_ack] if isinstance(m, bp.Sample)]
        assert after, f"restart {n}: no sample"
        s0 = after[0]
        # counter 0 at START + 2 ms (a skipped instant would be 10 ms later, an old sample earlier)
        assert s0.counter == 0, (n, s0)
        assert 2000 <= s0.board_us - handled_us <= 2000 + 1000, (n, s0.board_us - handled_us)
        firsts.append(s0.board_us - handled_us)
        assert [m.counter for m in after] == list(range(len(after))), n
        assert all(m.board_us == s0.board_us + period * m.counter for m in after), n
        # was the old run converting when START came? (its instants were every period from its
        # first; not after a STOP)
        if any(i_stop < i_ack and all(not i_stop < i < i_ack for i, _ in runs) for i_stop in stops):
            continue
        old_first = next(m for m in reversed(before) if m.counter == 0)
        phase = (handled_us - old_first.board_us) % period
        phases.append(round(phase))
        mid += phase < conv_us
    for i_stop in stops:
        i_start = min(i for i, _ in runs if i > i_stop)
        assert not any(isinstance(m, bp.Sample) for m in msgs[i_stop:i_start]), "a sample after STOP's ACK"
    assert mid >= 2, f"only {mid} of {len(runs)} restarts came mid-conversion"
    assert status.adc_overruns == 0, status
    print(f"{len(runs)} restarts, {mid} mid-conversion: first sample counter 0 at START + "
          f"{min(firsts):.0f}..{max(firsts):.0f} us (incl. the START frame's bytes), then exactly every {period} us")
