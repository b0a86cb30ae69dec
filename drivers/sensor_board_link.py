"""The sensor-board session over any frame transport (serial bytes or CAN messages).

:class:`LinkedSensorBoard` implements :class:`pbhw.interfaces.SensorBoard` on a
:class:`FrameTransport` of protocol frames (``firmware/PROTOCOL.md``); the serial and the CAN
drivers differ only in their transport. A background reader thread drains the link, keeps the
newest calibrated sample, the LED edges, the clock estimate and the counters, sends time-sync
requests and watches the heartbeat; public methods may be called from any thread.

The host starts every session (HELLO → INFO, LED_CONFIG, START, time sync) and re-establishes a
lost one (transport gone, missed heartbeats, a board reset) every ``reconnect_interval_s``; a
board reset restarts the clock estimate. :meth:`read_reward` raises
:class:`~pbhw.errors.StaleDataError` while the session is down or the newest sample is too old;
:meth:`outages` keeps the host intervals without readings. ``RewardSample.time`` and
``LedEdge.time`` are board time [s] (unwrapped; 0 after a reset), ``host_time`` the host clock;
:meth:`clock_estimate` maps between them. In full: docs/drivers.md.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from dataclasses import dataclass

from pbhw.clock import Clock, MonotonicClock
from pbhw.drivers import board_protocol as bp
from pbhw.drivers.board_calibration import BreakerState, RewardCalibration, default_sim_calibration
from pbhw.drivers.board_clock_sync import ClockEstimate, ClockSync
from pbhw.errors import (
    DeviceDisconnectedError,
    DeviceError,
    DeviceTimeoutError,
    InvalidArgumentError,
    InvalidCommandError,
    StaleDataError,
)
from pbhw.interfaces import BoardInfo, LedPattern, SensorBoard, requires_connection
from pbhw.samples import Health, LedEdge, RewardSample

log = logging.getLogger(__name__)

STATUS_PERIOD_S = 1.0
"""The board's heartbeat period [s] (PROTOCOL.md, STATUS)."""
PRBS_EXTENSION_FRACTION = 0.25
"""Pseudo-random LED pattern: a half period whose bit is 1 is lengthened by this fraction of
the full period [-] (half a 50 % half period)."""


class FrameTransport(ABC):
    """Sends and receives protocol frames; raises DeviceDisconnectedError when the link fails."""

    description: str = "transport"

    @abstractmethod
    def open(self) -> None:
        """Open the link (DeviceDisconnectedError if it cannot be opened now)."""

    @abstractmethod
    def close(self) -> None:
        """Close the link; idempotent."""

    @property
    @abstractmethod
    def is_open(self) -> bool: ...

    @abstractmethod
    def send(self, msg_type: int, seq: int, payload: bytes) -> None:
        """Send one frame."""

    @abstractmethod
    def receive(self, timeout_s: float) -> list[bp.Frame]:
        """Frames received within ``timeout_s`` [s] (returns as soon as any arrived)."""

    @abstractmethod
    def foreign_version(self) -> int | None:
        """The protocol version of the last well-formed frame of another version, if any."""

    @abstractmethod
    def restart(self) -> None:
        """Forget partial input and the sender's sequence (a new session)."""

    @abstractmethod
    def counters(self) -> dict[str, int]:
        """Link-level counters (CRC and framing errors, sequence gaps, ...)."""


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


class LinkedSensorBoard(SensorBoard):
    """The sensor board over a :class:`FrameTransport` (see the module docstring).

    Args:
        transport: The link.
        calibration: Reward-sensor calibration (default: :func:`default_sim_calibration`).
        name: Device name (errors, health).
        sample_rate_Hz: Reward-sensor rate sent with START, 1..200 [Hz].
        led_pattern: LED pattern applied at connect (None: LED off).
        clock: Host clock for ``host_time`` and staleness (default: monotonic).
        missed_heartbeats: The link is declared dead after this many STATUS periods without one.
        handshake_timeout_s: How long one session set-up may take [s].
        hello_retry_s: HELLO is repeated this often during the handshake [s] (a board that resets
            when the port opens, like an Arduino, misses the first).
        ack_timeout_s: How long a command waits for its ACK [s].
        reconnect_interval_s: Pause between reconnection attempts [s].
        time_sync_interval_s: Period of the time-sync requests once a session is up [s].
        auto_reconnect: Re-establish lost sessions in the background (else stay down).
    """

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

        self._lock = threading.RLock()
        self._cond = threading.Condition(self._lock)
        self._tx_lock = threading.Lock()
        self._tx_seq = 0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._connected = False
        self._session_up = False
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
        self.counters: dict[str, int] = dict.fromkeys(
            (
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
            ),
            0,
        )

    # ---------------------------------------------------------------- lifecycle
    @property
    def is_connected(self) -> bool:
        """True between :meth:`connect` and :meth:`close`, also while a lost link is being
        re-established (then :meth:`health` says so and readings are stale)."""
        return self._connected

    def connect(self) -> None:
        """Open the link and set up the session in the calling thread, then start the reader.

        Raises:
            BoardVersionError: The board speaks another protocol version.
            DeviceTimeoutError: No INFO or ACK within the handshake timeout.
            DeviceDisconnectedError: The link cannot be opened.
        """
        if self._connected:
            return
        self._stop.clear()
        try:
            self._establish()
        except BaseException:
            self._transport.close()
            raise
        self._connected = True
        self._thread = threading.Thread(target=self._run, name=f"{self.name}-reader", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop streaming and the LED (best effort), stop the reader, close the link. Idempotent."""
        if not self._connected:
            return
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._session_up:
            for t, p in ((bp.MsgType.STOP, b""), (bp.MsgType.LED_CONFIG, led_config_payload(None))):
                try:
                    self._send(t, p)
                except DeviceError:
                    break
        self._transport.close()
        with self._lock:
            self._session_up = False
            self._connected = False
            self._end_outage()

    def health(self) -> Health:
        with self._lock:
            counters = dict(self.counters)
            counters.update(self._transport.counters())
            if self._last_status is not None:
                s = self._last_status
                counters.update(
                    board_rx_ok=s.rx_ok,
                    board_rx_crc_errors=s.rx_crc_errors,
                    board_rx_framing_errors=s.rx_framing_errors,
                    board_tx_dropped=s.tx_dropped,
                    board_adc_overruns=s.adc_overruns,
                    board_uart_errors=s.uart_errors,
                )
            if not self._connected:
                return Health(False, False, "closed", counters)
            if not self._session_up:
                return Health(False, False, f"link down, reconnecting ({self._last_error})", counters)
            now = self._clock.now()
            if self._latest is None:
                return Health(True, True, "waiting for the first sample", counters)
            age = now - self._latest.host_time
            if age > 3.0 * self.sample_period_s:
                return Health(True, False, f"newest sample is {age * 1e3:.1f} ms old", counters)
            return Health(True, True, "streaming", counters)

    @requires_connection
    def info(self) -> BoardInfo:
        with self._lock:
            i = self._info
        assert i is not None  # set by the handshake before connect() returns
        fw = ".".join(str(v) for v in i.firmware)
        return BoardInfo(firmware_version=fw, protocol_version=i.protocol_version, board_id=i.board_id)

    @property
    def sample_period_s(self) -> float:
        """The board's sample period [s]: ``round(1e6 / rate)`` µs."""
        return round(1e6 / self._rate) * 1e-6

    @property
    def session_up(self) -> bool:
        """Whether a session is established now."""
        return self._session_up

    @property
    def auto_reconnect(self) -> bool:
        """Whether lost sessions are re-established in the background: then a caller that finds
        the link down should wait for it rather than close and reopen the driver."""
        return self._auto_reconnect

    # ---------------------------------------------------------------- readings
    @requires_connection
    def latest_reward(self) -> RewardSample | None:
        with self._lock:
            return self._latest

    @requires_connection
    def read_reward(self, max_age_s: float | None = None) -> RewardSample:
        """The newest sample; StaleDataError if the session is down, if there is none, or if it
        was received more than ``max_age_s`` [s] ago (default three sample periods)."""
        limit = 3.0 * self.sample_period_s if max_age_s is None else max_age_s
        if not limit > 0.0:
            raise InvalidArgumentError(f"max_age_s must be > 0, got {max_age_s}")
        with self._lock:
            s = self._latest
            age = math.inf if s is None else self._clock.now() - s.host_time
            if s is None or not self._session_up or age > limit:
                self.counters["stale_reads"] += 1
                raise StaleDataError(self.name if self._session_up else f"{self.name} (link down)", age, limit)
            return s

    def drain_rewards(self) -> list[RewardSample]:
        """Every sample received since the previous call (at most ``history``), oldest first."""
        with self._lock:
            out = list(self._history)
            self._history.clear()
            return out

    def drain_raw(self) -> list[bp.Sample]:
        """The raw SAMPLE messages (counts) received since the previous call, oldest first."""
        with self._lock:
            out = list(self._raw_history)
            self._raw_history.clear()
            return out

    def outages(self) -> list[Outage]:
        """Host-time intervals [s] during which the session was down."""
        with self._lock:
            return list(self._outages)

    def clock_estimate(self) -> ClockEstimate | None:
        """Board clock in terms of the host clock from the fastest round trips (None before any)."""
        with self._lock:
            return self._sync.estimate()

    def board_to_host_s(self, board_s: float) -> float | None:
        """Host time [s] of board time ``board_s`` (None before the first round trip)."""
        est = self.clock_estimate()
        return None if est is None else est.board_to_host(board_s)

    # ---------------------------------------------------------------- LED
    @requires_connection
    def set_led_pattern(self, pattern: LedPattern | None) -> None:
        """Start ``pattern`` (LED on first, 2 ms after the board handles it) or switch the LED
        off. While the session is down the pattern is kept and applied on reconnection."""
        payload = led_config_payload(pattern)
        with self._lock:
            self._pattern = pattern
            self._led_applied = False
            up = self._session_up
        if up:
            self._command(bp.MsgType.LED_CONFIG, payload)
            with self._lock:
                self._led_applied = True

    @requires_connection
    def led_edges(self) -> list[LedEdge]:
        with self._lock:
            edges, self._edges = self._edges, []
            return edges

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
            if self._session_up:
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
