"""The host codec of the sensor-board protocol: vectors, rejection, resync, sequence gaps,
cross-checks against the C host build, and a hypothesis fuzz of the stream parser."""

from __future__ import annotations

import os
import random
import shutil
import subprocess
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pbhw.drivers import board_protocol as bp
from pbhw.drivers.board_fuzz import mutate

FIRMWARE = Path(__file__).resolve().parents[2] / "firmware"


def test_crc_check_value() -> None:
    assert bp.crc16(b"123456789") == 0x29B1
    assert bp.crc16(b"") == 0xFFFF


@pytest.mark.parametrize(
    ("raw", "enc"),
    [
        (b"\x00", b"\x01\x01"),
        (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
        (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
        (bytes(range(1, 255)), b"\xff" + bytes(range(1, 255)) + b"\x01"),
    ],
)
def test_cobs_vectors(raw: bytes, enc: bytes) -> None:
    assert bp.cobs_encode(raw) == enc
    assert bp.cobs_decode(enc) == raw


def test_frame_layout_is_as_specified() -> None:
    wire = bp.encode_frame(bp.MsgType.TIME_REQ, 0x1234, b"\x01\x02\x03\x04")
    assert wire[0] == 0 and wire[-1] == 0 and 0 not in wire[1:-1]
    raw = bp.cobs_decode(wire[1:-1])
    assert raw[:4] == bytes([1, 0x10, 0x34, 0x12])
    assert raw[4:8] == b"\x01\x02\x03\x04"
    assert int.from_bytes(raw[8:], "little") == bp.crc16(raw[:8])


def test_rejects_and_counts() -> None:
    p = bp.StreamParser()
    good = bp.encode_frame(bp.MsgType.LED_EDGE, 5, bp.pack(bp.MsgType.LED_EDGE, 1, 2, 1))
    bad_crc = bytearray(good)
    bad_crc[4] ^= 0x01
    wrong_len = bp.encode_frame(bp.MsgType.SAMPLE, 6, b"\x01" * 14)
    foreign = bp.encode_frame(bp.MsgType.INFO, 7, bytes(20), version=2)
    too_long = b"\x00" + b"\x55" * 200 + b"\x00"
    frames = p.feed(b"\x13\x37garbage" + good + bytes(bad_crc) + wrong_len + foreign + too_long + good)
    assert [f.seq for f in frames] == [5, 5]
    s = p.stats
    assert s.crc_errors == 1
    assert s.version_errors == 1 and s.last_foreign_version == 2
    assert s.by_reason["LENGTH"] == 1 and s.by_reason["LONG"] == 1
    assert s.framing_errors == 3  # leading garbage chunk, wrong length, over-long
    assert bp.decode_message(frames[0]) == bp.LedEdgeMsg(1, 2, True)


def test_byte_at_a_time_and_sequence_gaps() -> None:
    p = bp.StreamParser()
    stream = b"".join(bp.encode_frame(bp.MsgType.STOP, s & 0xFFFF) for s in [65533, 65534, 65535, 0, 3, 4])
    out = []
    for b in stream:
        out += p.feed(bytes([b]))
    assert [f.seq for f in out] == [65533, 65534, 65535, 0, 3, 4]
    assert p.stats.seq_gaps == 1 and p.stats.lost_frames == 2


def test_message_round_trip() -> None:
    info = bp.Info(1, (1, 2, 3), "PBSB0001", 1, 0xFFFFFFF0, 100, 3)
    f = bp.StreamParser().feed(bp.encode_frame(bp.MsgType.INFO, 0, bp.pack_info(info)))[0]
    assert bp.decode_message(f) == info
    f = bp.StreamParser().feed(bp.encode_frame(bp.MsgType.LOG, 1, bp.pack_log(2, "hello")))[0]
    assert bp.decode_message(f) == bp.Log(2, "hello")
    with pytest.raises(bp.ProtocolError):
        bp.encode_frame(bp.MsgType.LOG, 0, bytes(65))
    with pytest.raises(bp.ProtocolError):
        bp.pack(bp.MsgType.START, 70000)


def test_unwrapper() -> None:
    u = bp.Unwrapper()
    assert [u(x) for x in [0xFFFFFF00, 0xFFFFFFF0, 0x10, 0x8]] == [
        0xFFFFFF00, 0xFFFFFFF0, (1 << 32) + 0x10, (1 << 32) + 0x8,
    ]


# ---------------------------------------------------------------- cross-check with C


@pytest.fixture(scope="module")
def pbframe() -> Path:
    if shutil.which("gcc") is None and shutil.which("cc") is None:
        if os.environ.get("CI"):
            pytest.fail("gcc is required in CI (Debian package: gcc)")
        pytest.skip("needs a C compiler: apt-get install gcc make")
    subprocess.run(["make", "-s", "-C", str(FIRMWARE), "host"], check=True)
    return FIRMWARE / "build" / "host" / "pbframe"


def _random_frames(rng: random.Random, n: int) -> list[tuple[int, int, int, bytes]]:
    out = []
    for _ in range(n):
        t = rng.choice(list(bp.MsgType))
        length = bp.payload_len(t)
        if length is None:
            length = rng.randint(1, 64)
        payload = _possible(int(t), bytes(rng.choice([0, rng.randrange(256)]) for _ in range(length)))
        out.append((1, int(t), rng.randrange(65536), payload))
    return out


def _possible(t: int, payload: bytes) -> bytes:
    """``payload`` with the fields the decoder checks made possible (SAMPLE counts <= 4092 and
    flags bit 0, LED_EDGE state 0/1), so that an uncorrupted frame is always accepted."""
    p = bytearray(payload)
    if t == bp.MsgType.SAMPLE and len(p) == 15:
        for i in (8, 10, 12):
            p[i : i + 2] = (int.from_bytes(p[i : i + 2], "little") % (bp.ADC_COUNTS_MAX + 1)).to_bytes(2, "little")
        p[14] &= 1
    if t == bp.MsgType.LED_EDGE and len(p) == 9:
        p[8] &= 1
    return bytes(p)


def test_c_encodes_python_decodes(pbframe: Path) -> None:
    frames = _random_frames(random.Random(1), 2000)
    text = "".join(f"{v} {t} {s} {p.hex() or '-'}\n" for v, t, s, p in frames)
    wire = subprocess.run([pbframe, "encode"], input=text.encode(), capture_output=True, check=True).stdout
    expected = b"".join(bp.encode_frame(t, s, p, v) for v, t, s, p in frames)
    assert wire == expected  # byte-identical encoders
    got = bp.StreamParser().feed(wire)
    assert [(f.version, f.type, f.seq, f.payload) for f in got] == frames


def test_python_encodes_c_decodes_with_corruption(pbframe: Path) -> None:
    rng = random.Random(2)
    frames = _random_frames(rng, 2000)
    stream = bytearray()
    for _v, t, s, p in frames:
        stream += bp.encode_frame(t, s, p)
    for _ in range(300):  # corrupt bytes, never a delimiter into something else
        i = rng.randrange(len(stream))
        stream[i] = rng.randrange(256)
    out = subprocess.run([pbframe, "decode"], input=bytes(stream), capture_output=True, check=True).stdout
    lines = out.decode().splitlines()
    c_frames = [tuple(line.split()) for line in lines[:-1]]
    py = bp.StreamParser()
    py_frames = [(str(f.version), str(f.type), str(f.seq), f.payload.hex() or "-") for f in py.feed(bytes(stream))]
    py.feed(b"\x00")
    assert c_frames == py_frames
    originals = {(str(v), str(t), str(s), p.hex() or "-") for v, t, s, p in frames}
    assert set(py_frames) <= originals
    assert len(py_frames) >= 2000 - 2 * 300
    ok, crc, framing, _version = (int(x) for x in lines[-1].split()[1:])
    assert ok == len(py_frames) == py.stats.frames
    st_ = py.stats
    assert crc + framing == st_.crc_errors + st_.framing_errors + st_.version_errors + st_.value_errors


# ---------------------------------------------------------------- what the checks guarantee
#
# CRC-16/CCITT-FALSE (0x1021 = (x + 1) p(x), Hamming distance 4 up to 32,751 bits) detects every
# error of 1, 2 or 3 flipped bits and every odd number of flipped bits in the decoded frame, every
# burst of up to 16 bits inside version..payload, any error confined to the CRC field and every
# burst of up to 12 bits anywhere. It does not detect every longer burst that crosses from the
# payload into the CRC field (stored little-endian), nor a larger corruption: those pass with
# probability about 2^-16 (firmware/PROTOCOL.md, "Error detection"). The tests below check the
# guarantee on fresh random inputs (not derandomized), its limits, and that a frame passing the
# CRC with impossible values is still rejected. The rate of accepted corrupted frames is measured
# by `python -m pbhw.drivers.board_fuzz`, not here.

_types = st.sampled_from([bp.MsgType.SAMPLE, bp.MsgType.LED_EDGE, bp.MsgType.STATUS, bp.MsgType.LOG])


def _raw(t: int, seq: int, data: bytes) -> bytes:
    """The decoded frame (version..crc) of a possible payload built from ``data``."""
    payload = _possible(t, _payload_for(t, data))
    return bp.cobs_decode(bp.encode_frame(t, seq, payload)[1:-1])


def _parse_raw(raw: bytes | bytearray) -> bp.Frame | bp.Reject:
    return bp.parse_chunk(bp.cobs_encode(bytes(raw)))


def _flip(raw: bytes, bits: list[int]) -> bytearray:
    """``raw`` with the given bits flipped; bit i is bit 7 - i % 8 of byte i // 8 (MSB first, the
    CRC's order)."""
    out = bytearray(raw)
    for i in bits:
        out[i // 8] ^= 0x80 >> (i % 8)
    return out


def _payload_for(t: int, data: bytes) -> bytes:
    n = bp.payload_len(t)
    return data if n is None else (data * 64)[:n]


@settings(max_examples=3000, deadline=None)
@given(t=_types, seq=st.integers(0, 0xFFFF), data=st.binary(min_size=1, max_size=64), pick=st.randoms())
def test_crc_detects_every_error_it_guarantees(t: int, seq: int, data: bytes, pick: random.Random) -> None:
    raw = _raw(t, seq, data)
    nbits = 8 * len(raw)
    body_bits = 8 * (len(raw) - bp.CRC_LEN)
    errors = [
        pick.sample(range(nbits), pick.randint(1, 3)),  # 1..3 bits anywhere
        pick.sample(range(nbits), pick.choice([5, 7, 9, 11])),  # an odd number anywhere
        pick.sample(range(body_bits, nbits), pick.randint(1, 16)),  # inside the CRC field
    ]
    length = pick.randint(1, 16)  # a burst of `length` bits (first and last flipped) inside version..payload
    if length <= body_bits:
        first = pick.randrange(body_bits - length + 1)
        inner = [first + k for k in range(1, length - 1) if pick.random() < 0.5]
        errors.append(sorted({first, first + length - 1, *inner}))
    length = pick.randint(1, 12)  # a burst of up to 12 bits anywhere, across the CRC field too
    first = pick.choice([pick.randrange(nbits - length + 1), max(0, body_bits - pick.randint(1, length))])
    inner = [first + k for k in range(1, length - 1) if pick.random() < 0.5]
    errors.append(sorted({first, first + length - 1, *inner}))
    for bits in errors:
        assert _parse_raw(_flip(raw, bits)) == bp.Reject.CRC, (raw.hex(), bits)


def test_crc_can_miss_a_burst_across_the_little_endian_crc() -> None:
    """The limit of the burst guarantee: the CRC is stored little-endian, so a 13-bit burst from
    the last payload byte into the CRC field can pass it (found by exhaustive search, which finds
    none of 12 bits or fewer). On a LOG
    nothing else can tell; on a SAMPLE this one sets an undefined flag and the value check stops it."""
    for t, data, accepted in [(bp.MsgType.LOG, b"\x01hello", True), (bp.MsgType.SAMPLE, bytes(15), False)]:
        raw = _raw(t, 7, data)
        body_bits = 8 * (len(raw) - bp.CRC_LEN)
        bits = [body_bits - 3, body_bits, body_bits + 5, body_bits + 9]  # 0x04 | 0x84 0x40
        assert max(bits) - min(bits) + 1 == 13
        corrupted = _flip(raw, bits)
        assert bp.crc16(corrupted[:-2]) == int.from_bytes(corrupted[-2:], "little")  # the CRC passes
        assert isinstance(_parse_raw(corrupted), bp.Frame) == accepted
        if not accepted:
            assert _parse_raw(corrupted) == bp.Reject.VALUE


def test_crc_misses_errors_that_are_multiples_of_its_polynomial() -> None:
    """A 17-bit burst equal to the generator x^16 + x^12 + x^5 + 1 inside the payload passes the CRC."""
    raw = _raw(bp.MsgType.LOG, 3, b"hello, board-to-host text")
    bits = [40 + k for k, on in enumerate(f"{0x11021:017b}") if on == "1"]
    corrupted = _flip(raw, bits)
    assert corrupted != raw
    assert bp.crc16(corrupted[:-2]) == int.from_bytes(corrupted[-2:], "little")
    assert isinstance(_parse_raw(corrupted), bp.Frame)  # a LOG has no field to check


@pytest.mark.parametrize(
    ("t", "fields", "accepted"),
    [
        (bp.MsgType.SAMPLE, (1, 2, 48031, 10, 10, 0), False),  # flex above 12 bits
        (bp.MsgType.SAMPLE, (1, 2, 10, 4093, 10, 0), False),  # above the largest reading 4092
        (bp.MsgType.SAMPLE, (1, 2, 10, 10, 65535, 1), False),
        (bp.MsgType.SAMPLE, (1, 2, 10, 10, 10, 2), False),  # an undefined flag
        (bp.MsgType.SAMPLE, (1, 2, 4092, 4092, 4092, 1), True),
        (bp.MsgType.SAMPLE, (1, 2, 0, 0, 0, 0), True),
        (bp.MsgType.LED_EDGE, (1, 2, 2), False),  # state other than on / off
        (bp.MsgType.LED_EDGE, (1, 2, 1), True),
    ],
)
def test_impossible_values_with_a_good_crc_are_rejected(t: int, fields: tuple[int, ...], accepted: bool) -> None:
    p = bp.StreamParser()
    frames = p.feed(bp.encode_frame(t, 4, bp.pack(t, *fields)))
    assert len(frames) == int(accepted)
    assert p.stats.value_errors == int(not accepted)
    assert p.stats.by_reason.get("VALUE", 0) == int(not accepted)
    assert p.stats.crc_errors == p.stats.framing_errors == 0


_frame_st = st.tuples(_types, st.integers(0, 0xFFFF), st.binary(min_size=1, max_size=64))


def _cobs_data_positions(wire: bytes) -> list[int]:
    """Indices of the COBS data bytes (not delimiters, not code bytes) of a stream of frames."""
    out, i = [], 0
    while i < len(wire):
        if wire[i] == 0:
            i += 1
            continue
        code = wire[i]
        out += range(i + 1, min(i + code, len(wire)))
        i += code
    return out


@settings(max_examples=1000, deadline=None)
@given(frames=st.lists(_frame_st, min_size=1, max_size=6), pick=st.randoms())
def test_one_corrupted_data_byte_is_never_accepted(frames: list[tuple[int, int, bytes]], pick: random.Random) -> None:
    """Replacing one COBS data byte by another non-zero value is an error confined to one byte of
    version..crc: it is always detected, and the other frames of the stream are delivered."""
    payloads = [(int(t), s, _possible(t, _payload_for(t, d))) for t, s, d in frames]
    clean = b"".join(bp.encode_frame(t, s, p) for t, s, p in payloads)
    stream = bytearray(clean)
    i = pick.choice(_cobs_data_positions(clean))
    stream[i] = pick.choice([b for b in range(1, 256) if b != clean[i]])
    p = bp.StreamParser()
    got = [(f.type, f.seq, f.payload) for f in p.feed(bytes(stream))]
    hit = clean[: i + 1].count(0) // 2  # frames before the corrupted one (each has 2 delimiters)
    assert got == payloads[:hit] + payloads[hit + 1 :]
    assert p.stats.crc_errors == 1


@settings(max_examples=2100, deadline=None, suppress_health_check=list(HealthCheck))
@given(frames=st.lists(_frame_st, min_size=1, max_size=6), seed=st.integers(0, 2**32 - 1))
def test_fuzz_mutated_streams(frames: list[tuple[int, int, bytes]], seed: int) -> None:
    """Fresh mutated streams (bit flips, replaced, lost and inserted bytes): the parser never
    raises, and every frame it delivers is an original or, rarely (a corruption the CRC missed),
    a well-formed frame with possible values. How rarely: ``python -m pbhw.drivers.board_fuzz``."""
    rng = random.Random(seed)
    payloads = [(int(t), s, _possible(t, _payload_for(t, d))) for t, s, d in frames]
    originals = set(payloads)
    clean = b"".join(bp.encode_frame(t, s, p) for t, s, p in payloads)
    for _ in range(STREAMS_PER_EXAMPLE):
        stream, _ = mutate(clean, rng)
        p = bp.StreamParser()
        cut = rng.randrange(len(stream) + 1)
        got = p.feed(stream[:cut]) + p.feed(stream[cut:])
        for f in got:
            if (f.type, f.seq, f.payload) in originals:
                continue
            want = bp.payload_len(f.type)  # None: LOG (1..64 bytes) or a type the parser passes on
            if want is not None:
                assert len(f.payload) == want
            else:
                assert int(f.type == bp.MsgType.LOG) <= len(f.payload) <= bp.MAX_PAYLOAD
            assert bp.check_values(f.type, f.payload)
            assert f.type not in (bp.MsgType.SAMPLE, bp.MsgType.LED_EDGE) or bp.decode_message(f) is not None


STREAMS_PER_EXAMPLE = 50


@settings(max_examples=2100, deadline=None, suppress_health_check=list(HealthCheck))
@given(seed=st.integers(0, 2**32 - 1), prefix=st.binary(max_size=200))
def test_fuzz_random_streams(seed: int, prefix: bytes) -> None:
    rng = random.Random(seed)
    for _ in range(STREAMS_PER_EXAMPLE):
        p = bp.StreamParser()
        junk = prefix + bytes(rng.choice([0, rng.randrange(256)]) for _ in range(rng.randrange(100)))
        for f in p.feed(junk):  # a random chunk may pass a 16-bit CRC; it must still be well formed
            assert len(f.payload) <= bp.MAX_PAYLOAD
            assert bp.check_values(f.type, f.payload)
            bp.decode_message(f)
        good = bp.encode_frame(bp.MsgType.STOP, 9)
        assert p.feed(good)[-1] == bp.Frame(bp.MsgType.STOP, 9, b"")  # resync after garbage
