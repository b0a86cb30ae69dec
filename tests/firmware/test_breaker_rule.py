"""The firmware's breaker rule (firmware/src/breaker.h, compiled for the host) against the
host's BreakerState with the default calibration, on the same 12-bit readings: the flag in
every SAMPLE and the host's own state must agree on every sample, also at the counts next to
the thresholds that only a reading straddling a voltage step produces."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest
from pbsim_harness import FIRMWARE, require_tools

from pbhw.drivers.board_calibration import BreakerState, default_sim_calibration


@pytest.fixture(scope="module")
def breaker_rule() -> Path:
    require_tools()
    out = subprocess.run(["make", "-s", "-C", str(FIRMWARE), "build/host/breaker_rule"], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
    return FIRMWARE / "build" / "host" / "breaker_rule"


def firmware_states(exe: Path, readings: list[int]) -> list[bool]:
    out = subprocess.run([str(exe)], input="".join(f"{r}\n" for r in readings), capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return [line == "1" for line in out.stdout.split()]


def host_states(readings: list[int]) -> list[bool]:
    """What the host driver computes for each SAMPLE (sensor_board_link: volts, then state)."""
    cal = default_sim_calibration()
    state = BreakerState(cal.breaker)
    return [state.update(cal.volts(r)) for r in readings]


def threshold_counts() -> tuple[int, int]:
    """The lowest count the host reads as above on and the highest below off."""
    cal = default_sim_calibration()
    on = next(c for c in range(4093) if cal.volts(c) > cal.breaker.on_threshold_V)
    off = max(c for c in range(4093) if cal.volts(c) < cal.breaker.off_threshold_V)
    return on, off


def test_every_count_switches_the_state_as_on_the_host(breaker_rule: Path) -> None:
    on, off = threshold_counts()
    assert (on, off) == (2458, 1638)  # 3.0 V and 2.0 V at 4096 counts per 5 V (the datasheet's transfer)
    # From off, hold each count for 3 samples, then return to 0; from on, the same, then 4092.
    readings: list[int] = []
    for c in range(4093):
        readings += [c] * 3 + [0] * 3
    readings += [4092] * 3
    for c in range(4093):
        readings += [c] * 3 + [4092] * 3
    fw = firmware_states(breaker_rule, readings)
    host = host_states(readings)
    assert len(fw) == len(host) == len(readings)
    bad = [i for i, (a, b) in enumerate(zip(fw, host, strict=True)) if a != b]
    assert not bad, [(i, readings[i], fw[i], host[i]) for i in bad[:5]]
    # and the thresholds are where the host puts them: a count switches the state iff beyond them
    first = [fw[6 * c + 2] for c in range(4093)]
    assert first == [c >= on for c in range(4093)]
    start = 6 * 4093 + 3
    second = [fw[start + 6 * c + 2] for c in range(4093)]
    assert second == [c > off for c in range(4093)]


def test_bouncing_readings_near_the_thresholds_agree(breaker_rule: Path) -> None:
    on, off = threshold_counts()
    rng = np.random.default_rng(0)
    near = np.r_[np.arange(on - 4, on + 5), np.arange(off - 4, off + 5), [0, 409, 2046, 3682, 4092]]
    readings = [int(c) for c in rng.choice(near, size=20000)]
    # runs of one count, as a held voltage gives, between the single bounces
    readings += [int(c) for c in np.repeat(rng.choice(near, size=2000), rng.integers(1, 5, size=2000))]
    fw = firmware_states(breaker_rule, readings)
    host = host_states(readings)
    assert fw == host
    assert sum(np.diff(np.asarray(fw, dtype=int)) != 0) > 100  # the state did switch, many times
