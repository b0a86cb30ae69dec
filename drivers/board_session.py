"""The sensor-board session machinery under :class:`~pbhw.drivers.sensor_board_link.LinkedSensorBoard`.

:class:`BoardSession` sends commands and waits for their ACKs, runs the handshake (HELLO → INFO,
LED_CONFIG, START, a burst of time-sync requests), and runs the background reader thread: it
drains the link, dispatches each message (samples, LED edges, ACKs, time-sync replies, heartbeats,
logs), sends the periodic time-sync requests, watches the heartbeat and re-establishes a lost
session (transport gone, missed heartbeats, a board reset), recording each :class:`Outage`.
In full: docs/drivers.md.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass

from pbhw.clock import Clock, MonotonicClock
from pbhw.drivers import board_protocol as bp
from pbhw.drivers.board_calibration import BreakerState, RewardCalibration, default_sim_calibration
from pbhw.drivers.board_clock_sync import ClockSync
from pbhw.drivers.frame_transport import FrameTransport
from pbhw.errors import DeviceDisconnectedError, DeviceError, DeviceTimeoutError, InvalidCommandError
from pbhw.interfaces import LedPattern, SensorBoard
from pbhw.samples import LedEdge, RewardSample

log = logging.getLogger(__name__)

STATUS_PERIOD_S = 1.0
"""The board's heartbeat period [s] (PROTOCOL.md, STATUS)."""
PRBS_EXTENSION_FRACTION = 0.25
"""Pseudo-random LED pattern: a half period whose bit is 1 is lengthened by this fraction of
the full period [-] (half a 50 % half period)."""

COUNTER_NAMES = (
    "samples",
    "samples_lost",
    "edges",
    "stale_reads",
    "sessions",
    "disconnects",
    "link_dead",
    "board_resets",
    "heartbeats",
    "time_syncs",
    "time_syncs_rejected",
    "out_of_range",
    "logs",
    "version_errors",
)
"""The session's counters, in ``counters`` (``health()`` adds the link's and the board's)."""


@dataclass(frozen=True, slots=True)
class Outage:
    """A stretch of host time [s] without readings because the session was lost: from the last
    sample before the loss to the new session (``end_s`` None: ongoing); ``reason`` says why."""

    start_s: float
    end_s: float | None
    reason: str


def led_config_payload(pattern: LedPattern | None) -> bytes:
    """The LED_CONFIG payload of ``pattern`` (None: off). InvalidCommandError when the pattern
    is outside what the board accepts (each half 1 ms .. 10 s)."""
    if pattern is None:
        return bp.pack(bp.MsgType.LED_CONFIG, bp.LED_OFF, 0, 0, 0, 0)
    if not (math.isfinite(pattern.period_s) and pattern.period_s > 0 and 0.0 < pattern.duty < 1.0):
        raise InvalidCommandError(f"LED pattern needs period_s > 0 and 0 < duty < 1, got {pattern}")
    on_us = round(pattern.period_s * pattern.duty * 1e6)
    off_us = round(pattern.period_s * 1e6) - on_us
    ext_us = round(pattern.period_s * PRBS_EXTENSION_FRACTION * 1e6) if pattern.pseudo_random else 0
    if not (1000 <= on_us <= 10_000_000 and 1000 <= off_us <= 10_000_000):
        raise InvalidCommandError(f"LED on/off times must be 1 ms .. 10 s, got {on_us} / {off_us} µs")
    seed = pattern.seed & 0xFFFF or 1
    mode = bp.LED_PRBS if pattern.pseudo_random else bp.LED_FIXED
    return bp.pack(bp.MsgType.LED_CONFIG, mode, on_us, off_us, ext_us, seed)


class BoardSession(SensorBoard):
    """The session machinery of :class:`~pbhw.drivers.sensor_board_link.LinkedSensorBoard`
    (which documents the arguments): the state the reader thread keeps, sending, the session's
    set-up and loss, and the dispatch of what the board sends."""

    def __init__(
        self,
        transport: FrameTransport,
        calibration: RewardCalibration | None = None,
        *,
        name: str = "board",
        sample_rate_Hz: int = 100,
        led_pattern: LedPattern | None = None,
        clock: Clock | None = None,
        missed_heartbeats: int = 3,
        handshake_timeout_s: float = 3.0,
        hello_retry_s: float = 0.5,
        ack_timeout_s: float = 1.0,
        reconnect_interval_s: float = 0.2,
        time_sync_interval_s: float = 0.25,
        auto_reconnect: bool = True,
        history: int = 100_000,
    ) -> None:
        super().__init__(name)
        if not 1 <= sample_rate_Hz <= 200:
            raise InvalidCommandError(f"sample_rate_Hz must be 1..200, got {sample_rate_Hz}")
        if missed_heartbeats < 1:
            raise InvalidCommandError(f"missed_heartbeats must be >= 1, got {missed_heartbeats}")
        led_config_payload(led_pattern)  # validate early
        self._transport = transport
        self.calibration = calibration or default_sim_calibration()
        self._rate = int(sample_rate_Hz)
        self._pattern = led_pattern
        self._clock: Clock = clock or MonotonicClock()
        self._missed_heartbeats = missed_heartbeats
        self._handshake_timeout_s = handshake_timeout_s
        self._hello_retry_s = hello_retry_s
        self._ack_timeout_s = ack_timeout_s
        self._reconnect_interval_s = reconnect_interval_s
        self._time_sync_interval_s = time_sync_interval_s
        self._auto_reconnect = auto_reconnect
        self._init_reader_state(history)

    def _init_reader_state(self, history: int) -> None:
        """The reader's state before the first session: locks, thread, session, clock sync and
        the readings (the last ``history`` samples kept), the counters at 0."""
        self._lock = threading.RLock()
        self._cond = threading.Condition(self._lock)
        self._tx_lock = threading.Lock()
        self._tx_seq = 0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._connected = False
        self._session_up = False
        # LED edges are taken from the moment LED_CONFIG is sent during a session's set-up: the
        # board's first edge follows 2 ms after it, before the set-up may be done.
        self._edges_live = False
        self._info: bp.Info | None = None
        self._handshake_info: bp.Info | None = None
        self._acks: dict[int, int] = {}
        self._unwrap = bp.Unwrapper()
        self._sync = ClockSync()
        self._sync_pending: dict[int, float] = {}
        self._sync_token = 0
        self._next_sync_s = 0.0
        self._sync_burst = 0
        self._breaker = BreakerState(self.calibration.breaker)
        self._latest: RewardSample | None = None
        self._history: deque[RewardSample] = deque(maxlen=history)
        self._raw_history: deque[bp.Sample] = deque(maxlen=history)
        self._edges: list[LedEdge] = []
        self._last_counter: int | None = None
        self._seq_base = 0
        self._next_seq = 0
        self._last_status: bp.Status | None = None
        self._last_status_host_s = 0.0
        self._outages: list[Outage] = []
        self._led_applied = False
        self._last_error = ""
        self.counters: dict[str, int] = dict.fromkeys(COUNTER_NAMES, 0)

    # ---------------------------------------------------------------- sending
    def _send(self, msg_type: int, payload: bytes) -> int:
        with self._tx_lock:
            seq = self._tx_seq
            self._tx_seq = (seq + 1) & 0xFFFF
            self._transport.send(msg_type, seq, payload)
            return seq

    def _command(self, msg_type: int, payload: bytes, pump: bool = False, attempts: int = 3) -> None:
        """Send a command and wait for its ACK, resending it (the commands are idempotent) when
        the ACK does not come, e.g. because it was damaged on the wire. ``pump``: the calling
        thread reads the link itself (the reader thread, or connect() before it starts)."""
        name = bp.MsgType(msg_type).name
        wait_s = self._ack_timeout_s / attempts
        for _ in range(attempts):
            seq = self._send(msg_type, payload)
            deadline = time.monotonic() + wait_s
            if pump:
                while seq not in self._acks and time.monotonic() < deadline:
                    self._pump(0.02)
            with self._cond:
                if not pump:
                    self._cond.wait_for(lambda s=seq: s in self._acks, timeout=max(0.0, deadline - time.monotonic()))  # type: ignore[misc]
                result = self._acks.pop(seq, None)
            if result is None:
                continue
            if result != 0:
                raise DeviceError(f"{self.name}: board refused {name}: {bp.ACK_RESULTS.get(result, result)}")
            return
        raise DeviceTimeoutError(f"{self.name}: no ACK to {name} within {self._ack_timeout_s} s")

    def _request_time(self, now: float) -> None:
        with self._lock:
            self._sync_token = (self._sync_token + 1) & 0xFFFFFFFF
            token = self._sync_token
            for old in [k for k, t0 in self._sync_pending.items() if now - t0 > 2.0]:
                del self._sync_pending[old]
            self._sync_pending[token] = self._clock.now()
        self._send(bp.MsgType.TIME_REQ, bp.pack(bp.MsgType.TIME_REQ, token))

    # ---------------------------------------------------------------- session
    def _establish(self) -> None:
        """Open the link and run the handshake and configuration (raises on failure)."""
        tr = self._transport
        if not tr.is_open:
            tr.open()
        tr.restart()
        with self._lock:
            self._handshake_info = None
            self._acks.clear()
        start = time.monotonic()
        next_hello = start
        while True:
            now = time.monotonic()
            if now - start > self._handshake_timeout_s:
                raise DeviceTimeoutError(
                    f"{self.name}: no INFO from the board on {tr.description} within {self._handshake_timeout_s} s"
                )
            if now >= next_hello:
                self._send(bp.MsgType.HELLO, bp.pack(bp.MsgType.HELLO, bp.PROTOCOL_VERSION))
                next_hello = now + self._hello_retry_s
            self._pump(0.02)
            info = self._handshake_info
            if info is not None:
                break
            foreign = tr.foreign_version()
            if foreign is not None:
                self.counters["version_errors"] += 1
                raise bp.BoardVersionError(self.name, bp.PROTOCOL_VERSION, foreign)
        if info.protocol_version != bp.PROTOCOL_VERSION:
            self.counters["version_errors"] += 1
            raise bp.BoardVersionError(self.name, bp.PROTOCOL_VERSION, info.protocol_version)
        first = self._info is None
        reset = first or not (info.flags & 1)
        with self._lock:
            self._info = info
            if reset:
                if not first:
                    self.counters["board_resets"] += 1
                    log.warning("%s: the board was reset (reset cause 0x%02x)", self.name, info.reset_cause)
                self._unwrap.reset()
                self._sync.reset()
                self._sync_pending.clear()
                self._breaker.reset()
                self._last_counter = None
                self._seq_base = self._next_seq
                self._led_applied = False
        if not self._led_applied:
            with self._lock:
                self._edges_live = True
            self._command(bp.MsgType.LED_CONFIG, led_config_payload(self._pattern), pump=True)
            self._led_applied = True
        if reset:
            self._command(bp.MsgType.START, bp.pack(bp.MsgType.START, self._rate), pump=True)
        with self._lock:
            now_h = self._clock.now()
            self._last_status_host_s = now_h
            self._session_up = True
            self._sync_burst = 8
            self._next_sync_s = now_h
            self.counters["sessions"] += 1
            self._end_outage()
            self._cond.notify_all()

    def _end_outage(self) -> None:
        if self._outages and self._outages[-1].end_s is None:
            o = self._outages[-1]
            self._outages[-1] = Outage(o.start_s, self._clock.now(), o.reason)

    def _outage_start(self) -> float:
        """When the readings of a session being lost now stopped: its last sample's receipt,
        or, if it had none, when it began (now, for the first session)."""
        now = self._clock.now()
        last = self._latest
        previous_end = self._outages[-1].end_s if self._outages else None
        if last is None or (previous_end is not None and last.host_time < previous_end):
            return now if previous_end is None else min(now, previous_end)
        return min(now, last.host_time)

    def _lose_session(self, reason: str) -> None:
        with self._lock:
            self._edges_live = False
            if self._session_up:
                self._session_up = False
                self.counters["disconnects"] += 1
                self._outages.append(Outage(self._outage_start(), None, reason))
                log.warning("%s: session lost: %s", self.name, reason)
            self._last_error = reason
        self._transport.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            if not self._session_up:
                if not self._auto_reconnect:
                    self._stop.wait(0.05)
                    continue
                try:
                    self._establish()
                except bp.BoardVersionError as exc:
                    self._last_error = str(exc)
                    self._transport.close()
                    self._stop.wait(5 * self._reconnect_interval_s)
                except DeviceError as exc:
                    self._last_error = str(exc)
                    self._transport.close()
                    self._stop.wait(self._reconnect_interval_s)
                continue
            try:
                self._pump(0.02)
            except DeviceDisconnectedError as exc:
                self._lose_session(f"link failed: {exc}")
                continue
            now = self._clock.now()
            if now - self._last_status_host_s > self._missed_heartbeats * STATUS_PERIOD_S:
                with self._lock:
                    self.counters["link_dead"] += 1
                self._lose_session(f"no heartbeat for {now - self._last_status_host_s:.1f} s")
                continue
            if now >= self._next_sync_s:
                try:
                    self._request_time(now)
                except DeviceDisconnectedError as exc:
                    self._lose_session(f"link failed: {exc}")
                    continue
                if self._sync_burst > 0:
                    self._sync_burst -= 1
                    self._next_sync_s = now + 0.02
                else:
                    self._next_sync_s = now + self._time_sync_interval_s

    # ---------------------------------------------------------------- receiving
    def _pump(self, timeout_s: float) -> None:
        frames = self._transport.receive(timeout_s)
        if not frames:
            return
        now = self._clock.now()
        with self._lock:
            for f in frames:
                self._dispatch(f, now)
            self._cond.notify_all()

    def _dispatch(self, frame: bp.Frame, now: float) -> None:
        msg = bp.decode_message(frame)
        if isinstance(msg, bp.Sample):
            if self._session_up:
                self._on_sample(msg, now)
        elif isinstance(msg, bp.LedEdgeMsg):
            if self._session_up or self._edges_live:
                t = self._unwrap(msg.board_us) * 1e-6
                self._edges.append(LedEdge(time=t, host_time=now, on=msg.on, seq=msg.counter))
                self.counters["edges"] += 1
        elif isinstance(msg, bp.Ack):
            self._acks[msg.acked_seq] = msg.result
        elif isinstance(msg, bp.TimeResp):
            t0 = self._sync_pending.pop(msg.token, None)
            if t0 is not None and self._session_up:
                ok = self._sync.add(t0, now, self._unwrap(msg.rx_us) * 1e-6, self._unwrap(msg.tx_us) * 1e-6)
                self.counters["time_syncs" if ok else "time_syncs_rejected"] += 1
        elif isinstance(msg, bp.Status):
            self._last_status = msg
            self._last_status_host_s = now
            self.counters["heartbeats"] += 1
            if self._session_up and not (msg.flags & 1):
                self._board_reset_detected("heartbeat says not streaming")
        elif isinstance(msg, bp.Info):
            self._handshake_info = msg
        elif isinstance(msg, bp.Log):
            self.counters["logs"] += 1
            log.info("%s: board log [%d]: %s", self.name, msg.level, msg.text)
            if self._session_up and msg.text == "boot":
                self._board_reset_detected("boot log")

    def _board_reset_detected(self, why: str) -> None:
        # Re-run the session set-up from the reader thread; its INFO shows the reset.
        self._session_up = False
        self._edges_live = False
        self.counters["disconnects"] += 1
        self._outages.append(Outage(self._outage_start(), None, f"board reset ({why})"))
        self._last_error = f"board reset ({why})"
        log.warning("%s: board reset detected: %s", self.name, why)

    def _on_sample(self, msg: bp.Sample, now: float) -> None:
        cal = self.calibration
        if self._last_counter is not None and msg.counter != self._last_counter + 1:
            if msg.counter <= self._last_counter:  # counter restarted without a detected reset
                self._seq_base = self._next_seq - msg.counter
            else:
                self.counters["samples_lost"] += msg.counter - self._last_counter - 1
        self._last_counter = msg.counter
        if not (cal.cap.in_range(msg.flex) and cal.dial.in_range(msg.pot)):
            self.counters["out_of_range"] += 1
        volts = cal.volts(msg.breaker)
        seq = self._seq_base + msg.counter
        self._next_seq = seq + 1
        sample = RewardSample(
            time=self._unwrap(msg.board_us) * 1e-6,
            host_time=now,
            seq=seq,
            cap_angle_rad=cal.cap(msg.flex),
            dial_angle_rad=cal.dial(msg.pot),
            breaker_volts=volts,
            breaker_on=self._breaker.update(volts),
        )
        self._latest = sample
        self._history.append(sample)
        self._raw_history.append(msg)
        self.counters["samples"] += 1
