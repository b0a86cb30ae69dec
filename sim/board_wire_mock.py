"""The sim rig's sensor board at the wire: physical sensor models, the firmware's own protocol
code, and a pty that the serial driver cannot tell from a real port.

Once per sample instant: object joint angle [rad] → sensor model [V] (flex divider on the cap,
a 300° potentiometer on the dial, 4.5 V with contact bounce on the breaker) → the 12-bit
oversampled ADC [counts] → a SAMPLE frame built by ``firmware/protocol/pbproto.c`` through ctypes
(:class:`PbProto`; ``codec="python"`` uses :mod:`pbhw.drivers.board_protocol`, held byte for
byte equal) → the pty. Sensor constants: :mod:`pbhw.drivers.board_calibration`.

The mock runs in its own thread on its own board clock (the host's monotonic clock, or the
simulation time the sim rig publishes, :meth:`WireBoardMock.wake`); faults: ``corrupt_ppm``,
:meth:`WireBoardMock.pull_cable`, :meth:`WireBoardMock.reset_board`,
:meth:`WireBoardMock.power_off` / :meth:`WireBoardMock.power_on`. ``read_angle_rad`` is called
from the mock's thread: hand it a published snapshot, never a function reading a live
``MjData``. In full: docs/sim.md.
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import random
import select
import struct
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path

from pbhw.drivers import board_protocol as bp
from pbhw.drivers.board_calibration import (
    ADC_COUNTS_FULL_SCALE,
    ADC_COUNTS_MAX,
    BREAKER_ON_V,
    BreakerCalibration,
    BreakerState,
    flex_volts,
    pot_volts,
    volts_to_counts,
)
from pbhw.errors import InvalidArgumentError

FIRMWARE = Path(__file__).resolve().parents[1] / "firmware"
_MAX_WAIT_S = 0.005
"""Longest sleep of the board's loop [s] (bounds how late a pulled cable's new pty appears)."""
JOINT_SENSOR = {"cap_hinge": "cap", "dial_joint": "dial", "breaker_lever": "breaker"}
"""Which sensor channel each task object's joint drives."""


class _Frame(ctypes.Structure):
    _fields_ = [
        ("version", ctypes.c_uint8),
        ("type", ctypes.c_uint8),
        ("seq", ctypes.c_uint16),
        ("len", ctypes.c_uint8),
        ("payload", ctypes.c_uint8 * bp.MAX_PAYLOAD),
    ]


class _Rx(ctypes.Structure):
    _fields_ = [
        ("buf", ctypes.c_uint8 * bp.MAX_ENCODED),
        ("n", ctypes.c_uint8),
        ("overflow", ctypes.c_uint8),
        ("ok", ctypes.c_uint16),
        ("crc_errors", ctypes.c_uint16),
        ("framing_errors", ctypes.c_uint16),
        ("version_errors", ctypes.c_uint16),
    ]


class PbProto:
    """The firmware's protocol code (``pbproto.c``) through ctypes: frame building and the
    incremental receiver. Builds ``firmware/build/host/libpbproto.so`` if it is missing."""

    def __init__(self, path: Path | None = None) -> None:
        path = path or FIRMWARE / "build" / "host" / "libpbproto.so"
        if not path.exists():
            subprocess.run(["make", "-s", "-C", str(FIRMWARE), "host-lib"], check=True, capture_output=True)
        self.lib = ctypes.CDLL(str(path))
        self.lib.pb_build.argtypes = [ctypes.c_uint8, ctypes.c_uint16, ctypes.c_char_p, ctypes.c_uint8, ctypes.c_char_p]
        self.lib.pb_build.restype = ctypes.c_size_t
        self.lib.pb_rx_feed.argtypes = [ctypes.POINTER(_Rx), ctypes.c_uint8, ctypes.POINTER(_Frame)]
        self.lib.pb_rx_feed.restype = ctypes.c_int
        self.lib.pb_rx_init.argtypes = [ctypes.POINTER(_Rx)]
        self._rx = _Rx()
        self._frame = _Frame()
        self.lib.pb_rx_init(ctypes.byref(self._rx))

    def reset(self) -> None:
        """Forget partial input (the receiver after a power-up)."""
        self.lib.pb_rx_init(ctypes.byref(self._rx))

    def build(self, msg_type: int, seq: int, payload: bytes) -> bytes:
        out = ctypes.create_string_buffer(bp.MAX_ENCODED + 2)
        n = self.lib.pb_build(msg_type, seq, payload, len(payload), out)
        return out.raw[:n]

    def feed(self, data: bytes) -> list[bp.Frame]:
        frames = []
        for b in data:
            if self.lib.pb_rx_feed(ctypes.byref(self._rx), b, ctypes.byref(self._frame)):
                f = self._frame
                frames.append(bp.Frame(type=f.type, seq=f.seq, payload=bytes(f.payload[: f.len]), version=f.version))
        return frames


class _PyProto:
    """The same interface on the Python codec."""

    def __init__(self) -> None:
        self._parser = bp.StreamParser()

    def reset(self) -> None:
        self._parser.reset()

    def build(self, msg_type: int, seq: int, payload: bytes) -> bytes:
        return bp.encode_frame(msg_type, seq, payload)

    def feed(self, data: bytes) -> list[bp.Frame]:
        return self._parser.feed(data)


class WireBoardMock:
    """A sensor board served over a pty (see the module docstring).

    Args:
        read_angle_rad: The task object's joint angle [rad], called at each sample instant.
        sensor: Which sensor that joint drives: "cap", "dial" or "breaker".
        link: A symlink kept pointing at the current pty (stable port name); None: use :attr:`port`.
        drift_ppm: Board clock rate error [ppm].
        bounce_s: Breaker contact bounce after each change [s].
        corrupt_ppm: Output bytes per million with one bit flipped.
        seed: Seed of the bounce and corruption streams.
        codec: "c" (the firmware's pbproto.c via ctypes) or "python".
        clock_s: The board's time source [s] (None: the host's monotonic clock). With another
            source, call :meth:`wake` whenever it advances: the board's thread sleeps until then
            (or input, or ``_MAX_WAIT_S``).
    """

    def __init__(
        self,
        read_angle_rad: Callable[[], float],
        sensor: str,
        *,
        link: Path | None = None,
        drift_ppm: float = 30.0,
        bounce_s: float = 0.005,
        corrupt_ppm: int = 0,
        seed: int = 0,
        codec: str = "c",
        clock_s: Callable[[], float] | None = None,
    ) -> None:
        if sensor not in ("cap", "dial", "breaker"):
            raise InvalidArgumentError(f"sensor must be cap, dial or breaker, got {sensor!r}")
        self.read_angle_rad = read_angle_rad
        self.sensor = sensor
        self.link = link
        self.drift_ppm = drift_ppm
        self.bounce_s = bounce_s
        self.corrupt_ppm = corrupt_ppm
        self._rng = random.Random(seed)
        self._clock_s = clock_s or time.monotonic
        self._own_clock = clock_s is None
        self._wake_r = self._wake_w = -1  # a pipe while the thread runs
        self._proto: PbProto | _PyProto = PbProto() if codec == "c" else _PyProto()
        self._master = -1
        self._slave_path = ""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._pull_until = 0.0
        self._pull_pending = False
        self._powered = True
        self.tx_bytes = self.corrupted = 0
        self.cable_pulls = self.power_cycles = 0
        self._boot()

    @classmethod
    def from_world(cls, world: object, **kwargs: object) -> WireBoardMock:
        """A mock measuring ``world``'s task object (a :class:`pbhw.sim.world.SimWorld`) live:
        only while nothing steps the world (see the module docstring on thread safety)."""
        joint = world.task.joint  # type: ignore[attr-defined]
        return cls(world.object_angle_rad, JOINT_SENSOR[joint], **kwargs)  # type: ignore[attr-defined,arg-type]

    # ---------------------------------------------------------------- lifecycle
    @property
    def port(self) -> str:
        """The port to open: the link if any, else the current pty slave."""
        return str(self.link) if self.link else self._slave_path

    def start(self) -> WireBoardMock:
        """Open the pty (and the link) and start the board's thread."""
        self._stop.clear()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._open_pty()
        self._thread = threading.Thread(target=self._run, name="wire-board-mock", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the board's thread, close the pty, remove the link."""
        self._stop.set()
        self.wake()
        if self._thread:
            self._thread.join(timeout=5)
            self._thread = None
        self._close_pty()
        for fd in (self._wake_r, self._wake_w):
            if fd >= 0:
                os.close(fd)
        self._wake_r = self._wake_w = -1
        if self.link:
            self.link.unlink(missing_ok=True)

    @property
    def cable_in(self) -> bool:
        """Whether the pty is open (the cable plugged in)."""
        return self._master >= 0 and not self._pull_pending

    @property
    def powered(self) -> bool:
        """Whether the board is powered (running its firmware)."""
        return self._powered

    def pull_cable(self, duration_s: float | None = 0.5) -> None:
        """Remove the link now and have the board's thread close the pty at once; a new pty
        opens behind the link after ``duration_s`` [s] of host time (None: at
        :meth:`plug_cable`). The board keeps running meanwhile."""
        with self._lock:
            self._pull_pending = True
            if self.link:
                self.link.unlink(missing_ok=True)
            self._pull_until = math.inf if duration_s is None else time.monotonic() + duration_s
            self.cable_pulls += 1
        self.wake()

    def plug_cable(self) -> None:
        """End a cable pull now: the mock's thread opens a new pty behind the link."""
        with self._lock:
            self._pull_until = 0.0
        self.wake()

    def reset_board(self) -> None:
        """Power-cycle the board: streaming stops, clock and counters restart."""
        self.power_off()
        self.power_on()

    def power_off(self) -> None:
        """Cut the board's power: it stops sending and ignores (loses) what the host sends."""
        with self._lock:
            self._powered = False

    def power_on(self) -> None:
        """Power the board up (no-op if it is on): it boots with its clock and counters at
        zero, not streaming, and says so in a boot log."""
        with self._lock:
            if self._powered:
                return
            self._powered = True
            self.power_cycles += 1
            self._proto.reset()
            self._boot()
            self._send(bp.MsgType.LOG, bp.pack_log(1, "boot"))
        self.wake()

    # ---------------------------------------------------------------- board state
    def _boot(self) -> None:
        self._boot_s = self._clock_s()
        self._tx_seq = 0
        self._rate = 0
        self._next_sample_us: int | None = None
        self._counter = 0
        self._breaker = BreakerState(BreakerCalibration(3.0, 2.0, 3))
        self._contact: bool | None = None
        self._bounce_until_us = 0
        self._led_mode = 0
        self._led_on = False
        self._led_next_us = 0
        self._led_times = (0, 0, 0)
        self._lfsr = 1
        self._edge_counter = 0
        self._next_status_us = 1_000_000
        self._rx_ok = 0

    def board_us(self) -> int:
        """Board time now [µs], not wrapped."""
        return int((self._clock_s() - self._boot_s) * (1.0 + self.drift_ppm * 1e-6) * 1e6)

    def wake(self) -> None:
        """Wake the board's thread now (its external clock advanced)."""
        if self._wake_w >= 0:
            with contextlib.suppress(BlockingIOError, OSError):
                os.write(self._wake_w, b"\x01")

    def led_on_at(self, t_us: int) -> bool:
        """Whether the LED is lit at board time ``t_us`` [µs] (not before the last edge the
        board sent): its state stepped along the schedule, nothing sent. Off while unpowered."""
        with self._lock:
            if not self._powered or not self._led_mode:
                return False
            on, next_us, lfsr = self._led_on, self._led_next_us, self._lfsr
            while t_us >= next_us:
                on, next_us, lfsr = self._after_edge(not on, next_us, lfsr)
            return on

    def _after_edge(self, on: bool, t_us: int, lfsr: int) -> tuple[bool, int, int]:
        """The LED's state ``on`` after an edge at ``t_us``, the time of the next edge and the
        LFSR after it (a pseudo-random half period is lengthened when its bit is 1)."""
        on_us, off_us, ext_us = self._led_times
        half = on_us if on else off_us
        if self._led_mode == bp.LED_PRBS:
            bit = lfsr & 1
            lfsr = (lfsr >> 1) ^ (0xB400 if bit else 0)
            half += ext_us if bit else 0
        return on, t_us + half, lfsr

    def _open_pty(self) -> None:
        master, slave = os.openpty()
        self._slave_path = os.ttyname(slave)
        os.close(slave)  # the driver opens it by name
        os.set_blocking(master, False)
        self._master = master
        if self.link:
            tmp = self.link.with_name(self.link.name + ".tmp")
            tmp.unlink(missing_ok=True)
            tmp.symlink_to(self._slave_path)
            tmp.replace(self.link)

    def _close_pty(self) -> None:
        if self._master >= 0:
            os.close(self._master)
            self._master = -1

    def _send(self, msg_type: int, payload: bytes) -> None:
        wire = bytearray(self._proto.build(msg_type, self._tx_seq, payload))
        self._tx_seq = (self._tx_seq + 1) & 0xFFFF
        if self.corrupt_ppm:
            for i in range(len(wire)):
                if self._rng.randrange(1_000_000) < self.corrupt_ppm:
                    wire[i] ^= 1 << self._rng.randrange(8)
                    self.corrupted += 1
        self.tx_bytes += len(wire)
        if self._master < 0:
            return  # cable out: lost
        with contextlib.suppress(OSError):  # nobody has the port open, or its buffer is full: lost
            os.write(self._master, bytes(wire))

    # ---------------------------------------------------------------- sensor models
    def volts(self, now_us: int) -> tuple[float, float, float]:
        """Flex, potentiometer and breaker voltages [V] now."""
        angle = self.read_angle_rad()
        flex = flex_volts(angle if self.sensor == "cap" else 0.0)
        pot = pot_volts(angle if self.sensor == "dial" else 0.0)
        contact = self.sensor == "breaker" and angle > 0.0
        if self._contact is not None and contact != self._contact:
            self._bounce_until_us = now_us + int(self.bounce_s * 1e6)
        self._contact = contact
        closed = self._rng.random() < 0.5 if now_us < self._bounce_until_us else contact
        return flex, pot, BREAKER_ON_V if closed else 0.0

    @staticmethod
    def counts(volts: float) -> int:
        """12-bit ADC reading [counts] of ``volts``."""
        return min(ADC_COUNTS_MAX, max(0, round(volts_to_counts(volts))))

    # ---------------------------------------------------------------- the board's loop
    def _wait_s(self) -> float:
        """How long the board's loop may sleep [s] unless input or :meth:`wake` comes: on its
        own clock, until its next scheduled output (at most ``_MAX_WAIT_S``), so that it does
        not wake (and take the GIL from the driver) every millisecond; on an external clock
        ``_MAX_WAIT_S``: whoever advances that clock wakes it."""
        if not self._powered or not self._own_clock:
            return _MAX_WAIT_S
        due = [self._next_status_us]
        if self._next_sample_us is not None:
            due.append(self._next_sample_us)
        if self._led_mode:
            due.append(self._led_next_us)
        return min(_MAX_WAIT_S, max(0.0, (min(due) - self.board_us()) * 1e-6 / (1.0 + self.drift_ppm * 1e-6)))

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                if self._pull_pending:  # closed here, so that no read races the close
                    self._close_pty()
                    self._pull_pending = False
                if self._master < 0 and time.monotonic() >= self._pull_until:
                    self._open_pty()
                master = self._master
                wait_s = self._wait_s()
            fds = [self._wake_r, master] if master >= 0 else [self._wake_r]
            ready, _, _ = select.select(fds, [], [], wait_s)
            if self._wake_r in ready:
                with contextlib.suppress(BlockingIOError):
                    os.read(self._wake_r, 4096)
            data = b""
            if master >= 0 and master in ready:
                try:
                    data = os.read(master, 4096)
                except OSError:  # EIO: nobody has the port open (the driver closed it, or not yet opened)
                    time.sleep(min(max(wait_s, 0.0005), _MAX_WAIT_S))
            if data:
                with self._lock:
                    if self._powered:
                        for f in self._proto.feed(data):
                            self._handle(f)
            with self._lock:
                if self._powered:
                    self._tick(self.board_us())

    def _handle(self, f: bp.Frame) -> None:
        self._rx_ok += 1
        t, p = f.type, f.payload
        ack = struct.Struct("<BHB")
        if t == bp.MsgType.HELLO:
            flags = (1 if self._rate else 0) | (2 if self._led_mode else 0)
            now = self.board_us() & 0xFFFFFFFF
            info = bp.Info(bp.PROTOCOL_VERSION, (1, 0, 0), "PBSBWIRE", 1, now, self._rate, flags)
            self._send(bp.MsgType.INFO, bp.pack_info(info))
        elif t == bp.MsgType.START:
            (rate,) = struct.unpack("<H", p)
            ok = 1 <= rate <= 200
            if ok:
                self._rate, self._counter = rate, 0
                self._period_us = round(1e6 / rate)
                self._next_sample_us = self.board_us() + 2000
            self._send(bp.MsgType.ACK, ack.pack(t, f.seq, 0 if ok else 2))
        elif t == bp.MsgType.STOP:
            self._rate, self._next_sample_us = 0, None
            self._send(bp.MsgType.ACK, ack.pack(t, f.seq, 0))
        elif t == bp.MsgType.LED_CONFIG:
            mode, on, off, ext, seed = struct.unpack("<BIIIH", p)
            now = self.board_us()
            if self._led_on:
                self._edge(now, False)
            self._led_mode, self._led_times, self._lfsr = mode, (on, off, ext), seed or 1
            self._led_next_us = now + 2000
            self._send(bp.MsgType.ACK, ack.pack(t, f.seq, 0))
        elif t == bp.MsgType.TIME_REQ:
            now = self.board_us() & 0xFFFFFFFF
            self._send(bp.MsgType.TIME_RESP, p + struct.pack("<II", now, self.board_us() & 0xFFFFFFFF))
        else:
            self._send(bp.MsgType.ACK, ack.pack(t, f.seq, 3))

    def _edge(self, t_us: int, on: bool) -> None:
        self._led_on = on
        self._send(bp.MsgType.LED_EDGE, bp.pack(bp.MsgType.LED_EDGE, self._edge_counter, t_us & 0xFFFFFFFF, int(on)))
        self._edge_counter += 1

    def _tick(self, now_us: int) -> None:
        if self._next_sample_us is not None and now_us >= self._next_sample_us:
            t = self._next_sample_us
            flex, pot, brk = self.volts(now_us)
            c = [self.counts(v) for v in (flex, pot, brk)]
            on = self._breaker.update(c[2] * 5.0 / ADC_COUNTS_FULL_SCALE)
            payload = bp.pack(bp.MsgType.SAMPLE, self._counter, t & 0xFFFFFFFF, *c, int(on))
            self._send(bp.MsgType.SAMPLE, payload)
            self._counter += 1
            self._next_sample_us = t + self._period_us
        while self._led_mode and now_us >= self._led_next_us:
            t = self._led_next_us
            self._edge(t, not self._led_on)
            _, self._led_next_us, self._lfsr = self._after_edge(self._led_on, t, self._lfsr)
        if now_us >= self._next_status_us:
            flags = (1 if self._rate else 0) | (2 if self._led_mode else 0)
            t_st = self._next_status_us & 0xFFFFFFFF
            st = bp.pack(bp.MsgType.STATUS, t_st, self._rx_ok & 0xFFFF, 0, 0, 0, 0, 0, flags)
            self._send(bp.MsgType.STATUS, st)
            self._next_status_us += 1_000_000
