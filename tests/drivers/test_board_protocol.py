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
        payload = bytes(rng.choice([0, rng.randrange(256)]) for _ in range(length))
        out.append((1, int(t), rng.randrange(65536), payload))
    return out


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
    assert crc + framing == py.stats.crc_errors + py.stats.framing_errors + py.stats.version_errors


# ---------------------------------------------------------------- fuzz

_frame_st = st.tuples(
    st.sampled_from([bp.MsgType.SAMPLE, bp.MsgType.LED_EDGE, bp.MsgType.STATUS, bp.MsgType.LOG]),
    st.integers(0, 0xFFFF),
    st.binary(min_size=1, max_size=64),
)


def _payload_for(t: int, data: bytes) -> bytes:
    n = bp.payload_len(t)
    return data if n is None else (data * 64)[:n]


STREAMS_PER_EXAMPLE = 50
EXAMPLES = 2100  # 2 strategies x 2100 x 50 = 210,000 streams


@settings(max_examples=EXAMPLES, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(frames=st.lists(_frame_st, min_size=1, max_size=6), seed=st.integers(0, 2**32 - 1))
def test_fuzz_mutated_streams(frames: list[tuple[int, int, bytes]], seed: int) -> None:
    rng = random.Random(seed)
    originals = {(int(t), s, _payload_for(t, d)) for t, s, d in frames}
    clean = b"".join(bp.encode_frame(t, s, _payload_for(t, d)) for t, s, d in frames)
    for _ in range(STREAMS_PER_EXAMPLE):
        stream = bytearray(clean)
        for _m in range(rng.randint(1, 4)):
            op = rng.randrange(4)
            i = rng.randrange(len(stream))
            if op == 0:
                stream[i] ^= 1 << rng.randrange(8)
            elif op == 1:
                stream[i] = rng.randrange(256)
            elif op == 2:
                del stream[i]
                if not stream:
                    break
            else:
                stream.insert(i, rng.randrange(256))
        p = bp.StreamParser()
        cut = rng.randrange(len(stream) + 1)
        got = p.feed(stream[:cut]) + p.feed(stream[cut:])
        for f in got:
            assert (f.type, f.seq, f.payload) in originals
            bp.decode_message(f)


@settings(max_examples=EXAMPLES, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(seed=st.integers(0, 2**32 - 1), prefix=st.binary(max_size=200))
def test_fuzz_random_streams(seed: int, prefix: bytes) -> None:
    rng = random.Random(seed)
    for _ in range(STREAMS_PER_EXAMPLE):
        p = bp.StreamParser()
        junk = prefix + bytes(rng.choice([0, rng.randrange(256)]) for _ in range(rng.randrange(100)))
        for f in p.feed(junk):  # a random chunk may pass a 16-bit CRC; it must still be well formed
            assert len(f.payload) <= bp.MAX_PAYLOAD
            bp.decode_message(f)
        good = bp.encode_frame(bp.MsgType.STOP, 9)
        assert p.feed(good)[-1] == bp.Frame(bp.MsgType.STOP, 9, b"")  # resync after garbage
