"""The sensor board over a serial port (pyserial): USB-serial on the bench, a pty in simulation.

``SerialSensorBoard("/dev/ttyACM0")`` is the board driver of :mod:`pbhw.drivers.sensor_board_link`
(handshake, reconnection, heartbeat, clock estimate, calibrated readings) over
:class:`SerialTransport`, which frames bytes with the protocol's COBS framing and parses the
received stream with :class:`~pbhw.drivers.board_protocol.StreamParser` (resynchronising at
every ``0x00``; CRC, framing and sequence-gap counters survive reconnections).

A pulled cable shows as a failing read (pyserial's ``SerialException``; a pty whose other end
closed reads EIO) or, for a stalled link, as missing heartbeats; either way the port is closed
and reopened by name until the board answers again, so give a stable name (a udev symlink such
as ``/dev/serial/by-id/...``, or the harness's ``-L`` link in simulation).

A board that resets restarts its frame sequence at 0 mid-stream (its boot log arrives before
the host can start a new session): a frame with sequence 0 after a gap is counted as a
``sequence_restarts``, not as lost frames (a real wrap from 0xFFFF to 0 has no gap).
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import serial

from pbhw.clock import Clock
from pbhw.drivers import board_protocol as bp
from pbhw.drivers.board_calibration import RewardCalibration, load_reward_calibration
from pbhw.drivers.frame_transport import FrameTransport
from pbhw.drivers.sensor_board_link import LinkedSensorBoard
from pbhw.errors import DeviceDisconnectedError
from pbhw.interfaces import LedPattern

BAUDRATE = bp.BAUD_RATE


class SerialTransport(FrameTransport):
    """Protocol frames over a pyserial port.

    Args:
        port: Device path or pyserial URL.
        baudrate: Line rate [baud].
        write_timeout_s: A write blocked this long [s] counts as a failed link.
    """

    def __init__(self, port: str, baudrate: int = BAUDRATE, write_timeout_s: float = 0.5) -> None:
        self.port = port
        self.description = f"serial port {port}"
        self.baudrate = baudrate
        self.write_timeout_s = write_timeout_s
        self.parser = bp.StreamParser()
        self._ser: serial.Serial | None = None
        self.opens = 0
        self.skipped_bytes = 0
        self.sequence_restarts = 0
        self._last_seq: int | None = None
        self._skip_to_delimiter = True

    def open(self) -> None:
        try:
            self._ser = serial.serial_for_url(
                self.port, baudrate=self.baudrate, timeout=0.02, write_timeout=self.write_timeout_s
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            self._ser = None
            raise DeviceDisconnectedError(f"cannot open {self.port}: {exc}") from exc
        self.opens += 1

    def close(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            with contextlib.suppress(serial.SerialException, OSError):
                ser.close()

    @property
    def is_open(self) -> bool:
        return self._ser is not None

    def send(self, msg_type: int, seq: int, payload: bytes) -> None:
        ser = self._ser
        if ser is None:
            raise DeviceDisconnectedError(f"{self.port} is not open")
        try:
            ser.write(bp.encode_frame(msg_type, seq, payload))
        except (serial.SerialException, OSError) as exc:  # includes SerialTimeoutException
            raise DeviceDisconnectedError(f"write to {self.port} failed: {exc}") from exc

    def receive(self, timeout_s: float) -> list[bp.Frame]:
        ser = self._ser
        if ser is None:
            raise DeviceDisconnectedError(f"{self.port} is not open")
        try:
            if ser.timeout != timeout_s:
                ser.timeout = timeout_s
            data = ser.read(max(1, ser.in_waiting))
        except (serial.SerialException, OSError, TypeError) as exc:  # TypeError: pyserial on a closed fd
            raise DeviceDisconnectedError(f"read from {self.port} failed: {exc}") from exc
        if data and self._skip_to_delimiter:
            # The port was just opened mid-stream: what precedes the first delimiter is the
            # tail of a frame that started before we listened, not a link error.
            z = data.find(0)
            self.skipped_bytes += len(data) if z < 0 else z
            if z < 0:
                return []
            self._skip_to_delimiter = False
            data = data[z:]
        if not data:
            return []
        frames = self.parser.feed(data)
        st = self.parser.stats
        for f in frames:
            gap = 0 if self._last_seq is None else (f.seq - self._last_seq - 1) & 0xFFFF
            if f.seq == 0 and gap:  # the board restarted: the parser counted the restart as a gap
                st.seq_gaps -= 1
                st.lost_frames -= gap
                self.sequence_restarts += 1
            self._last_seq = f.seq
        return frames

    def foreign_version(self) -> int | None:
        return self.parser.stats.last_foreign_version

    def restart(self) -> None:
        self.parser.reset()
        self._last_seq = None
        self._skip_to_delimiter = True
        self.parser.stats.last_foreign_version = None

    def counters(self) -> dict[str, int]:
        st = self.parser.stats
        return {
            "frames": st.frames,
            "crc_errors": st.crc_errors,
            "framing_errors": st.framing_errors,
            "foreign_version_frames": st.version_errors,
            "value_errors": st.value_errors,
            "seq_gaps": st.seq_gaps,
            "lost_frames": st.lost_frames,
            "rx_bytes": st.bytes,
            "port_opens": self.opens,
            "skipped_bytes_at_open": self.skipped_bytes,
            "sequence_restarts": self.sequence_restarts,
        }


class SerialSensorBoard(LinkedSensorBoard):
    """The sensor board on a serial port (see :class:`LinkedSensorBoard` for the behaviour).

    Args:
        port: Serial device (prefer a stable name) or pyserial URL.
        calibration: A :class:`RewardCalibration`, a path to a ``reward_sensors`` calibration
            file (checked for ``name`` as its device), or None for the sim models' default.
        baudrate: Line rate [baud] (the firmware uses :data:`~pbhw.drivers.board_protocol.BAUD_RATE`).
        **kwargs: Passed to :class:`LinkedSensorBoard` (name, sample_rate_Hz, led_pattern,
            clock, missed_heartbeats, timeouts, ...).
    """

    def __init__(
        self,
        port: str,
        calibration: RewardCalibration | str | Path | None = None,
        *,
        baudrate: int = BAUDRATE,
        name: str = "board",
        sample_rate_Hz: int = 100,
        led_pattern: LedPattern | None = None,
        clock: Clock | None = None,
        **kwargs: float | int | bool,
    ) -> None:
        if isinstance(calibration, str | Path):
            calibration = load_reward_calibration(calibration, device=name)
        self.transport = SerialTransport(port, baudrate)
        super().__init__(
            self.transport,
            calibration,
            name=name,
            sample_rate_Hz=sample_rate_Hz,
            led_pattern=led_pattern,
            clock=clock,
            **kwargs,  # type: ignore[arg-type]
        )
