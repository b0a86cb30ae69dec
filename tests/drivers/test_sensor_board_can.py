"""The CAN mapping: the DBC file matches the mapping, and every message round-trips through the
DBC over python-can's virtual bus with identical decoded values."""

from __future__ import annotations

import random
import threading
import uuid
from collections.abc import Iterator

import can
import pytest

from pbhw.drivers import board_protocol as bp
from pbhw.drivers import sensor_board_can as sbc


@pytest.fixture
def buses() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    channel = f"pbhw-{uuid.uuid4().hex[:8]}"
    a = can.Bus(interface="virtual", channel=channel)
    b = can.Bus(interface="virtual", channel=channel)
    yield a, b
    a.shutdown()
    b.shutdown()


def test_dbc_file_is_the_mapping() -> None:
    disk, gen = sbc.load_database(), sbc.build_database()
    assert sorted(m.name for m in disk.messages) == sorted(bp.MsgType.__members__)
    for m in gen.messages:
        d = disk.get_message_by_name(m.name)
        assert (d.frame_id, d.length, d.is_fd, d.senders) == (m.frame_id, m.length, True, m.senders), m.name
        assert [(s.name, s.start, s.length, s.byte_order, s.is_signed) for s in d.signals] == [
            (s.name, s.start, s.length, s.byte_order, s.is_signed) for s in m.signals
        ], m.name
        # the signals cover exactly seq + the serial payload layout
        n = bp.payload_len(m.frame_id & 0xFF)
        if n is not None:
            assert sum(s.length for s in d.signals) == 16 + 8 * n, m.name


def _random_fields(rng: random.Random, msg_type: int) -> dict[str, int]:
    fields = {"seq": rng.randrange(1 << 16)}
    for name, size in sbc.FIELDS[msg_type]:
        fields[name] = rng.randrange(1 << (8 * size))
    if msg_type == bp.MsgType.SAMPLE:  # possible values only (the decoders reject others)
        fields.update(flex=fields["flex"] % 4093, pot=fields["pot"] % 4093, breaker=fields["breaker"] % 4093)
        fields["flags"] &= 1
    if msg_type == bp.MsgType.LED_EDGE:
        fields["on"] &= 1
    if msg_type == bp.MsgType.LOG:
        text = bytes(rng.randrange(32, 127) for _ in range(rng.randrange(1, sbc.LOG_TEXT_MAX + 1)))
        padded = text.ljust(sbc.LOG_TEXT_MAX, b"\0")
        fields["length"] = len(text)
        for i in range(7):
            fields[f"text{i}"] = int.from_bytes(padded[8 * i : 8 * i + 8], "little")
        fields["text7"] = int.from_bytes(padded[56:60], "little")
    return fields


def _payload(msg_type: int, fields: dict[str, int]) -> bytes:
    """The serial payload of these field values (PROTOCOL.md layout, little-endian)."""
    if msg_type == bp.MsgType.LOG:
        text = b"".join(fields[f"text{i}"].to_bytes(8, "little") for i in range(7))
        text += fields["text7"].to_bytes(4, "little")
        return bytes([fields["level"]]) + text[: fields["length"]]
    return b"".join(fields[name].to_bytes(size, "little") for name, size in sbc.FIELDS[msg_type])


@pytest.mark.parametrize("msg_type", list(bp.MsgType))
def test_every_message_round_trips_over_the_virtual_bus(
    msg_type: bp.MsgType, buses: tuple[can.BusABC, can.BusABC]
) -> None:
    db = sbc.load_database()
    dbc_msg = db.get_message_by_frame_id(sbc.can_id(msg_type))
    assert dbc_msg.name == msg_type.name
    rng = random.Random(int(msg_type))
    tx, rx = buses
    for _ in range(50):
        fields = _random_fields(rng, msg_type)
        payload = _payload(msg_type, fields)
        if msg_type in bp._LAYOUT:  # the payload is what the serial codec packs from these values
            assert len(payload) == bp.payload_len(msg_type)
        sent = sbc.frame_to_can(msg_type, fields["seq"], payload)
        # the driver's bytes are what cantools encodes from the DBC, and vice versa
        assert bytes(dbc_msg.encode(fields, padding=False)) == bytes(sent.data)
        tx.send(sent)
        got = rx.recv(1.0)
        assert got is not None and got.arbitration_id == sent.arbitration_id and got.is_fd
        assert db.decode_message(got.arbitration_id, got.data, decode_choices=False) == fields
        frame = sbc.can_to_frame(got)
        assert frame == bp.Frame(type=msg_type, seq=fields["seq"], payload=payload)
        if msg_type not in sbc.HOST_TO_BOARD:  # and the board messages decode as on serial
            serial = bp.parse_chunk(bp.encode_frame(msg_type, fields["seq"], payload)[1:-1])
            assert isinstance(serial, bp.Frame) and bp.decode_message(frame) == bp.decode_message(serial)


def test_foreign_can_traffic_is_ignored(buses: tuple[can.BusABC, can.BusABC]) -> None:
    tx, rx = buses
    t = sbc.CanTransport(bus=rx)
    t.open()
    tx.send(can.Message(arbitration_id=0x7FF, data=b"\x01\x02"))
    tx.send(can.Message(arbitration_id=sbc.can_id(bp.MsgType.SAMPLE), data=b"\x00" * 4, is_fd=True))  # too short
    tx.send(can.Message(arbitration_id=sbc.can_id(bp.MsgType.START), data=b"\x00" * 4, is_fd=True))  # host → board
    tx.send(sbc.frame_to_can(bp.MsgType.STATUS, 7, bp.pack(bp.MsgType.STATUS, 1, 2, 3, 4, 5, 6, 7, 1)))
    frames = t.receive(0.5)
    assert [f.type for f in frames] == [bp.MsgType.STATUS] and t.counters()["ignored_can"] == 3


def test_can_board_version_mismatch(buses: tuple[can.BusABC, can.BusABC]) -> None:
    board_bus, host_bus = buses

    def fake_board() -> None:  # answers HELLO with an INFO of protocol version 2
        msg = board_bus.recv(2.0)
        while msg is not None:
            f = sbc.can_to_frame(msg)
            if f is not None and f.type == bp.MsgType.HELLO:
                info = bp.Info(2, (2, 0, 0), "PBSB0002", 1, 123, 0, 0)
                board_bus.send(sbc.frame_to_can(bp.MsgType.INFO, 0, bp.pack_info(info)))
                return
            msg = board_bus.recv(2.0)

    t = threading.Thread(target=fake_board, daemon=True)
    t.start()
    board = sbc.CanSensorBoard(bus=host_bus)
    with pytest.raises(bp.BoardVersionError, match="speaks protocol version 2"):
        board.connect()
    t.join(3)
    assert not board.is_connected


def test_impossible_values_are_dropped_as_on_serial() -> None:
    good = bp.pack(bp.MsgType.SAMPLE, 1, 2, 4092, 0, 0, 1)
    bad = bp.pack(bp.MsgType.SAMPLE, 1, 2, 48031, 0, 0, 0)  # flex above 12 bits
    assert sbc.can_to_frame(sbc.frame_to_can(bp.MsgType.SAMPLE, 3, good)) == bp.Frame(bp.MsgType.SAMPLE, 3, good)
    assert sbc.can_to_frame(sbc.frame_to_can(bp.MsgType.SAMPLE, 3, bad)) is None
    assert sbc.can_to_frame(sbc.frame_to_can(bp.MsgType.LED_EDGE, 3, bp.pack(bp.MsgType.LED_EDGE, 1, 2, 2))) is None
