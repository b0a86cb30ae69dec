"""The sensor-board session over any frame transport (serial bytes or CAN messages).

:class:`LinkedSensorBoard` implements :class:`pbhw.interfaces.SensorBoard` on a
:class:`~pbhw.drivers.frame_transport.FrameTransport` of protocol frames (``firmware/PROTOCOL.md``);
the serial and the CAN drivers differ only in their transport. A background reader thread
(:mod:`pbhw.drivers.board_session`) drains the link, keeps the newest calibrated sample, the LED
edges, the clock estimate and the counters, sends time-sync requests and watches the heartbeat;
public methods may be called from any thread.

The host starts every session (HELLO → INFO, LED_CONFIG, START, time sync) and re-establishes a
lost one (transport gone, missed heartbeats, a board reset) every ``reconnect_interval_s``; a
board reset restarts the clock estimate. :meth:`read_reward` raises
:class:`~pbhw.errors.StaleDataError` while the session is down or the newest sample is too old;
:meth:`outages` keeps the host intervals without readings. ``RewardSample.time`` and
``LedEdge.time`` are board time [s] (unwrapped; 0 after a reset), ``host_time`` the host clock;
:meth:`clock_estimate` maps between them. In full: docs/drivers.md.
"""

from __future__ import annotations

import math
import threading

from pbhw.drivers import board_protocol as bp
from pbhw.drivers.board_clock_sync import ClockEstimate
from pbhw.drivers.board_session import BoardSession, Outage, led_config_payload
from pbhw.errors import DeviceError, InvalidArgumentError, StaleDataError
from pbhw.interfaces import BoardInfo, LedPattern, requires_connection
from pbhw.samples import Health, LedEdge, RewardSample


class LinkedSensorBoard(BoardSession):
    """The sensor board over a :class:`~pbhw.drivers.frame_transport.FrameTransport` (see the
    module docstring).

    Args:
        transport: The link.
        calibration: Reward-sensor calibration (default:
            :func:`~pbhw.drivers.board_calibration.default_sim_calibration`).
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
