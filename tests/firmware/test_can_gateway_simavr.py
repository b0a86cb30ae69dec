"""CanSensorBoard over python-can's virtual bus, against the real firmware in simavr behind a
serial-to-CAN gateway (SerialCanGateway)."""

from __future__ import annotations

import time
import uuid
from pathlib import Path

import can
from pbsim_harness import FirmwareBuild, Harness, start_harness

from pbhw.drivers.sensor_board_can import CanSensorBoard, SerialCanGateway
from pbhw.interfaces import LedPattern


def test_can_board_through_gateway(firmware_build: FirmwareBuild, tmp_path: Path, harnesses: list[Harness]) -> None:
    h = start_harness(firmware_build.pbsim, firmware_build.elf, tmp_path / "b.pty", "0 0 1000\n0 1 3000\n", tmp_path)
    harnesses.append(h)
    channel = f"pbhw-{uuid.uuid4().hex[:8]}"
    gw_bus, host_bus = can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)
    gw = SerialCanGateway(str(h.link), gw_bus).start()
    try:
        board = CanSensorBoard(bus=host_bus, led_pattern=LedPattern(period_s=0.05))
        with board:
            assert board.info().board_id == "PBSB0001"
            deadline = time.monotonic() + 10
            while board.health().counters["samples"] < 150 and time.monotonic() < deadline:
                time.sleep(0.02)
            health = board.health()
            raw = board.drain_raw()
            edges = board.led_edges()
            est = board.clock_estimate()
    finally:
        gw.stop()
        gw_bus.shutdown()
        host_bus.shutdown()
    lag_s = h.stop_lag_s()
    c = health.counters
    assert health.ok and c["samples"] >= 150 and c["lost_frames"] == 0 and c["samples_lost"] == 0, c
    assert all(abs(r.flex - 1000 * 4096 / 5000) <= 1 and abs(r.pot - 3000 * 4096 / 5000) <= 1 for r in raw)
    assert len(edges) >= 20
    # the harness paces simulated time to the host clock from clock0_s, to within its lag
    assert est is not None and abs(est.offset_s + h.clock0_s) < 0.01 + lag_s, (est, lag_s)
