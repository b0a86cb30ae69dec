"""The link and ADC constants agree across the firmware, the C protocol code and the host, and
the UART rate is one the board's 16 MHz clock really makes."""

from __future__ import annotations

import re
from pathlib import Path

from pbhw.drivers import board_calibration as bc
from pbhw.drivers import board_protocol as bp
from pbhw.drivers import sensor_board_serial

FIRMWARE = Path(__file__).resolve().parents[2] / "firmware"


def _define(path: Path, name: str) -> int:
    m = re.search(rf"^#define {name} \(?(\d+)u?L?", path.read_text(), re.MULTILINE | re.IGNORECASE)
    assert m, f"{name} not found in {path}"
    return int(m.group(1))


def test_baud_rate_is_made_within_half_a_percent_at_16_mhz() -> None:
    baud = _define(FIRMWARE / "src" / "config.h", "UART_BAUD")
    f_cpu = int(re.search(r"^F_CPU \?= (\d+)", (FIRMWARE / "Makefile").read_text(), re.MULTILINE).group(1))  # type: ignore[union-attr]
    ubrr = (f_cpu + 4 * baud) // (8 * baud) - 1  # the firmware's formula, U2X on
    real = f_cpu / (8 * (ubrr + 1))
    assert abs(real / baud - 1) < 0.005, (baud, ubrr, real)  # 115200 gave 117,647 baud, +2.1 %
    assert bp.BAUD_RATE == sensor_board_serial.BAUDRATE == baud
    assert f"UART {baud} baud" in (FIRMWARE / "PROTOCOL.md").read_text()


def test_adc_scale_is_the_datasheet_transfer_everywhere() -> None:
    per_vref = _define(FIRMWARE / "src" / "config.h", "ADC_COUNTS_PER_VREF")
    assert per_vref == bc.ADC_COUNTS_FULL_SCALE == 4096  # ADC = Vin * 1024 / Vref, 16 summed / 4
    assert _define(FIRMWARE / "protocol" / "pbproto.h", "PB_ADC_COUNTS_MAX") == bp.ADC_COUNTS_MAX == bc.ADC_COUNTS_MAX
    assert bp.ADC_COUNTS_MAX == (16 * 1023 + 2) >> 2
    cal = bc.default_sim_calibration()
    assert cal.volts(2048) == 2.5 and cal.volts(4096) == 5.0
