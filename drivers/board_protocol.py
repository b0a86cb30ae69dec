"""Host codec of the sensor-board wire protocol (``firmware/PROTOCOL.md``, version 1).

Frames are ``0x00 | COBS(version, type, seq u16, payload, CRC-16/CCITT-FALSE) | 0x00``, all
fields little-endian, payload at most 64 bytes. :class:`StreamParser` turns an arbitrary byte
stream into validated :class:`Frame` objects: it resynchronises at every ``0x00``, rejects
(and counts) over-long, undecodable, short, bad-CRC, wrong-version, wrong-length and
impossible-value frames, and counts gaps in the sender's sequence numbers. The message helpers
pack and unpack the payload of every message type. This module mirrors
``firmware/protocol/pbproto.c``.

What the checks guarantee (``firmware/PROTOCOL.md``, "Error detection"): CRC-16/CCITT-FALSE
detects every error of up to 3 flipped bits or an odd number of them, every error burst of up
to 16 bits inside version..payload or inside the CRC field, and of up to 12 bits anywhere (the
CRC is stored little-endian, so some 13..16-bit bursts across the payload's end pass); any other
corruption that still decodes to a frame passes the CRC with probability about 2^-16. So a
corrupted frame is occasionally accepted; the length-per-type and value checks
(:func:`check_values`) then stop most of those, not all.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from enum import IntEnum

from pbhw.errors import DeviceError, InvalidArgumentError

PROTOCOL_VERSION = 1
BAUD_RATE = 250_000
"""UART line rate [baud], 8N1: exact at the board's 16 MHz (U2X, UBRR 7; firmware/src/config.h)."""
MAX_PAYLOAD = 64
HEADER_LEN = 4
CRC_LEN = 2
MIN_RAW = HEADER_LEN + CRC_LEN
MAX_RAW = HEADER_LEN + MAX_PAYLOAD + CRC_LEN  # 70
MAX_ENCODED = MAX_RAW + MAX_RAW // 254 + 1  # 71
ADC_COUNTS_MAX = 4092
"""Largest 12-bit reading a SAMPLE can carry: 16 conversions of at most 1023 summed, ``(sum + 2) >> 2``."""


class ProtocolError(DeviceError):
    """A message could not be encoded or decoded."""


class MsgType(IntEnum):
    HELLO = 0x01
    INFO = 0x02
    START = 0x03
    STOP = 0x04
    LED_CONFIG = 0x05
    ACK = 0x06
    TIME_REQ = 0x10
    TIME_RESP = 0x11
    SAMPLE = 0x20
    LED_EDGE = 0x21
    STATUS = 0x30
    LOG = 0x40


# struct layout of each fixed-length payload (little-endian); LOG is variable
_LAYOUT: dict[int, struct.Struct] = {
    MsgType.HELLO: struct.Struct("<B"),
    MsgType.INFO: struct.Struct("<BBBB8sBIHB"),
    MsgType.START: struct.Struct("<H"),
    MsgType.STOP: struct.Struct("<"),
    MsgType.LED_CONFIG: struct.Struct("<BIIIH"),
    MsgType.ACK: struct.Struct("<BHB"),
    MsgType.TIME_REQ: struct.Struct("<I"),
    MsgType.TIME_RESP: struct.Struct("<III"),
    MsgType.SAMPLE: struct.Struct("<IIHHHB"),
    MsgType.LED_EDGE: struct.Struct("<IIB"),
    MsgType.STATUS: struct.Struct("<IHHHHHHB"),
}


def payload_len(msg_type: int) -> int | None:
    """Fixed payload length of ``msg_type``; None for LOG (1..64) or an unknown type."""
    s = _LAYOUT.get(msg_type)
    return None if s is None else s.size


# ---------------------------------------------------------------- CRC and COBS


def _make_crc_table() -> list[int]:
    table = []
    for b in range(256):
        crc = b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
        table.append(crc)
    return table


_CRC_TABLE = _make_crc_table()


def crc16(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, xorout 0)."""
    crc = 0xFFFF
    tab = _CRC_TABLE
    for b in data:
        crc = ((crc << 8) & 0xFFFF) ^ tab[(crc >> 8) ^ b]
    return crc


def cobs_encode(data: bytes) -> bytes:
    """COBS-encode ``data``; the result contains no 0x00."""
    out = bytearray()
    for block in _cobs_blocks(data):
        out += block
    return bytes(out)


def _cobs_blocks(data: bytes) -> list[bytes]:
    blocks: list[bytes] = []
    start = 0
    n = len(data)
    while True:
        end = start
        while end < n and data[end] != 0 and end - start < 254:
            end += 1
        chunk = data[start:end]
        blocks.append(bytes([len(chunk) + 1]) + chunk)
        if end - start == 254:
            start = end  # a full group carries no implied zero
            if start > n:
                break
            continue
        if end >= n:
            break
        start = end + 1  # skip the zero this group stands for
    return blocks


def cobs_decode(data: bytes) -> bytes:
    """Decode one COBS block sequence; raises ValueError if malformed."""
    out = bytearray()
    i = 0
    n = len(data)
    while i < n:
        code = data[i]
        if code == 0:
            raise InvalidArgumentError("zero byte inside a COBS frame")
        end = i + code
        if end > n:
            raise InvalidArgumentError("COBS code points past the end of the frame")
        chunk = data[i + 1 : end]
        if 0 in chunk:
            raise InvalidArgumentError("zero byte inside a COBS frame")
        out += chunk
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


# ---------------------------------------------------------------- frames


@dataclass(frozen=True, slots=True)
class Frame:
    """One validated frame."""

    type: int
    seq: int
    payload: bytes
    version: int = PROTOCOL_VERSION


def encode_frame(msg_type: int, seq: int, payload: bytes = b"", version: int = PROTOCOL_VERSION) -> bytes:
    """The complete wire bytes of one frame, with both delimiters."""
    if len(payload) > MAX_PAYLOAD:
        raise ProtocolError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    if not 0 <= seq <= 0xFFFF or not 0 <= msg_type <= 0xFF or not 0 <= version <= 0xFF:
        raise ProtocolError(f"header out of range: version={version} type={msg_type} seq={seq}")
    raw = struct.pack("<BBH", version, msg_type, seq) + bytes(payload)
    raw += struct.pack("<H", crc16(raw))
    return b"\x00" + cobs_encode(raw) + b"\x00"


class Reject(IntEnum):
    """Why a delimited chunk was rejected."""

    COBS = 2
    SHORT = 3
    LONG = 4
    CRC = 5
    VERSION = 6
    LENGTH = 7
    VALUE = 8


def check_values(msg_type: int, payload: bytes) -> bool:
    """True if the fields of a board → host payload of the right length are possible values:
    SAMPLE counts at most :data:`ADC_COUNTS_MAX` and flags only bit 0, LED_EDGE state 0 or 1.
    Other types have no field the decoder can check and pass."""
    if msg_type == MsgType.SAMPLE:
        _counter, _t, flex, pot, breaker, flags = _LAYOUT[MsgType.SAMPLE].unpack(payload)
        return max(flex, pot, breaker) <= ADC_COUNTS_MAX and flags & ~1 == 0
    if msg_type == MsgType.LED_EDGE:
        return payload[8] <= 1
    return True


def parse_chunk(chunk: bytes, version: int = PROTOCOL_VERSION) -> Frame | Reject:
    """Validate the bytes between two delimiters (non-empty, no 0x00 inside): size, COBS, CRC,
    version, the payload length of the type, then the field values (:func:`check_values`)."""
    if len(chunk) > MAX_ENCODED:
        return Reject.LONG
    try:
        raw = cobs_decode(chunk)
    except ValueError:
        return Reject.COBS
    if len(raw) < MIN_RAW:
        return Reject.SHORT
    if len(raw) > MAX_RAW:
        return Reject.LONG
    if crc16(raw[:-CRC_LEN]) != raw[-2] | (raw[-1] << 8):
        return Reject.CRC
    frame = Frame(type=raw[1], seq=raw[2] | (raw[3] << 8), payload=raw[HEADER_LEN:-CRC_LEN], version=raw[0])
    if raw[0] != version:
        return Reject.VERSION
    want = payload_len(frame.type)
    if frame.type == MsgType.LOG:
        if len(frame.payload) < 1:
            return Reject.LENGTH
    elif want is not None and len(frame.payload) != want:
        return Reject.LENGTH
    if not check_values(frame.type, frame.payload):
        return Reject.VALUE
    return frame


@dataclass
class ParserStats:
    """Counters of a :class:`StreamParser`."""

    frames: int = 0
    crc_errors: int = 0
    framing_errors: int = 0  # COBS, short, over-long, wrong length
    version_errors: int = 0
    value_errors: int = 0  # good CRC and length, impossible field values (check_values)
    seq_gaps: int = 0  # number of gap events
    lost_frames: int = 0  # frames missing according to the sequence numbers
    bytes: int = 0
    last_foreign_version: int | None = None
    by_reason: dict[str, int] = field(default_factory=dict)


class StreamParser:
    """Incremental parser of a board byte stream.

    ``feed(data)`` returns the valid frames completed by ``data``, oldest first. Bytes before
    the first delimiter, and every rejected chunk, are counted and dropped; parsing resumes at
    the next ``0x00``. Sequence gaps are counted per sender: a frame whose seq is not the
    previous + 1 (mod 2^16) adds the difference to ``lost_frames`` (``reset_sequence()`` after
    a reconnect or board reset, so the restart is not counted as a gap).
    """

    def __init__(self, version: int = PROTOCOL_VERSION) -> None:
        self.version = version
        self.stats = ParserStats()
        self._buf = bytearray()
        self._overflow = False
        self._last_seq: int | None = None

    def reset_sequence(self) -> None:
        self._last_seq = None

    def reset(self) -> None:
        """Forget partial input (e.g. after reopening the port)."""
        self._buf.clear()
        self._overflow = False
        self._last_seq = None

    def _reject(self, reason: Reject) -> None:
        st = self.stats
        if reason == Reject.CRC:
            st.crc_errors += 1
        elif reason == Reject.VERSION:
            st.version_errors += 1
        elif reason == Reject.VALUE:
            st.value_errors += 1
        else:
            st.framing_errors += 1
        st.by_reason[reason.name] = st.by_reason.get(reason.name, 0) + 1

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        frames: list[Frame] = []
        data = bytes(data)
        self.stats.bytes += len(data)
        start = 0
        while True:
            z = data.find(0, start)
            if z < 0:
                rest = data[start:]
                if not self._overflow:
                    self._buf += rest
                    if len(self._buf) > MAX_ENCODED:
                        self._overflow = True
                        self._buf.clear()
                return frames
            piece = data[start:z]
            start = z + 1
            if self._overflow:
                self._overflow = False
                self._buf.clear()
                self._reject(Reject.LONG)
                continue
            if self._buf:
                chunk = bytes(self._buf) + piece
                self._buf.clear()
            else:
                chunk = piece
            if not chunk:
                continue
            result = parse_chunk(chunk, self.version)
            if isinstance(result, Reject):
                if result == Reject.VERSION:
                    self.stats.last_foreign_version = cobs_decode(chunk)[0]
                self._reject(result)
                continue
            self.stats.frames += 1
            if self._last_seq is not None:
                gap = (result.seq - self._last_seq - 1) & 0xFFFF
                if gap:
                    self.stats.seq_gaps += 1
                    self.stats.lost_frames += gap
            self._last_seq = result.seq
            frames.append(result)


# ---------------------------------------------------------------- messages


@dataclass(frozen=True, slots=True)
class Info:
    protocol_version: int
    firmware: tuple[int, int, int]
    board_id: str
    reset_cause: int
    board_us: int
    sample_rate_hz: int
    flags: int


@dataclass(frozen=True, slots=True)
class Ack:
    acked_type: int
    acked_seq: int
    result: int


@dataclass(frozen=True, slots=True)
class TimeResp:
    token: int
    rx_us: int
    tx_us: int


@dataclass(frozen=True, slots=True)
class Sample:
    counter: int
    board_us: int
    flex: int
    pot: int
    breaker: int
    flags: int

    @property
    def breaker_on(self) -> bool:
        return bool(self.flags & 1)


@dataclass(frozen=True, slots=True)
class LedEdgeMsg:
    counter: int
    board_us: int
    on: bool


@dataclass(frozen=True, slots=True)
class Status:
    board_us: int
    rx_ok: int
    rx_crc_errors: int
    rx_framing_errors: int
    tx_dropped: int
    adc_overruns: int
    uart_errors: int
    flags: int


@dataclass(frozen=True, slots=True)
class Log:
    level: int
    text: str


ACK_RESULTS = {0: "ok", 1: "bad length", 2: "bad value", 3: "unknown type"}
LED_OFF, LED_FIXED, LED_PRBS = 0, 1, 2

Message = Info | Ack | TimeResp | Sample | LedEdgeMsg | Status | Log


def pack(msg_type: int, *fields: object) -> bytes:
    """Pack the payload of a fixed-layout message type from its fields in table order."""
    try:
        return _LAYOUT[msg_type].pack(*fields)
    except KeyError:
        raise ProtocolError(f"no fixed layout for message type 0x{msg_type:02x}") from None
    except struct.error as exc:
        raise ProtocolError(f"cannot pack type 0x{msg_type:02x} from {fields}: {exc}") from exc


def pack_info(info: Info) -> bytes:
    return pack(
        MsgType.INFO, info.protocol_version, *info.firmware, info.board_id.encode("ascii")[:8],
        info.reset_cause, info.board_us & 0xFFFFFFFF, info.sample_rate_hz, info.flags,
    )


def pack_log(level: int, text: str) -> bytes:
    data = text.encode("ascii", "replace")[: MAX_PAYLOAD - 1]
    return bytes([level]) + data


def decode_message(frame: Frame) -> Message | None:
    """The typed message of a board → host frame; None for host → board or unknown types."""
    t, p = frame.type, frame.payload
    if t == MsgType.LOG:
        return Log(p[0], p[1:].decode("ascii", "replace"))
    layout = _LAYOUT.get(t)
    if layout is None or len(p) != layout.size:
        return None
    v = layout.unpack(p)
    if t == MsgType.INFO:
        return Info(v[0], (v[1], v[2], v[3]), v[4].rstrip(b"\x00").decode("ascii", "replace"), v[5], v[6], v[7], v[8])
    if t == MsgType.ACK:
        return Ack(*v)
    if t == MsgType.TIME_RESP:
        return TimeResp(*v)
    if t == MsgType.SAMPLE:
        return Sample(*v)
    if t == MsgType.LED_EDGE:
        return LedEdgeMsg(v[0], v[1], bool(v[2]))
    if t == MsgType.STATUS:
        return Status(*v)
    return None


class Unwrapper:
    """Unwraps the board's u32 microsecond clock into a monotonic int (wraps every 2^32 µs)."""

    def __init__(self) -> None:
        self._last: int | None = None
        self._epoch = 0

    def reset(self) -> None:
        self._last = None
        self._epoch = 0

    def __call__(self, us: int) -> int:
        if self._last is not None:
            d = (us - self._last) & 0xFFFFFFFF
            if d < 0x80000000:  # forward (possibly across a wrap)
                if us < self._last:
                    self._epoch += 1
            elif us > self._last:  # small step back across a wrap boundary
                self._epoch -= 1
        self._last = us
        return self._epoch * (1 << 32) + us


class BoardVersionError(ProtocolError):
    """The board speaks another protocol version than this host.

    Attributes:
        host_version: The version this host speaks.
        board_version: The version the board's frames carry.
    """

    def __init__(self, device: str, host_version: int, board_version: int) -> None:
        super().__init__(
            f"{device}: the sensor board speaks protocol version {board_version}, this host speaks "
            f"{host_version}; flash the firmware of this pbhw (make -C firmware) or use a matching pbhw"
        )
        self.host_version = host_version
        self.board_version = board_version
