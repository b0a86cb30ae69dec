"""Long clean-link run: SerialSensorBoard against the firmware in simavr (unpaced, as fast as
simavr runs) for a given simulated time; prints the link counters as JSON.

    python -m pbhw.drivers.bench_board_link --sim-s 600 [--corrupt-ppm 0] [--json out.json]

Needs ``make -C firmware firmware simavr`` (gcc-avr, avr-libc, simavr, libsimavr-dev). A clean
link must show zero CRC errors, zero framing errors, zero sequence gaps and no lost samples.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import tempfile
import time
from pathlib import Path

from pbhw.drivers.sensor_board_serial import SerialSensorBoard
from pbhw.interfaces import LedPattern

FIRMWARE = Path(__file__).resolve().parents[1] / "firmware"


def run(sim_s: float, corrupt_ppm: int = 0) -> dict[str, float | int | str]:
    """Run the harness for ``sim_s`` simulated seconds; returns counters and timings."""
    with tempfile.TemporaryDirectory() as tmp:
        script = Path(tmp) / "script.txt"
        script.write_text("0 0 2000\n0 1 2500\n0 2 500\n")
        link = Path(tmp) / "board.pty"
        args = [str(FIRMWARE / "build/simavr/pbsim"), "-d", str(sim_s), "-s", str(script), "-L", str(link)]
        if corrupt_ppm:
            args += ["-c", str(corrupt_ppm)]
        proc = subprocess.Popen(
            [*args, str(FIRMWARE / "build/avr/sensor_board.elf")], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True,
        )
        assert proc.stdout is not None
        while not proc.stdout.readline().startswith("PTY "):
            pass
        t0 = time.monotonic()
        board = SerialSensorBoard(str(link), led_pattern=LedPattern(period_s=0.06), missed_heartbeats=10)
        with board:
            last = None
            while proc.poll() is None:
                time.sleep(0.2)
                raw = board.drain_raw()
                if raw:
                    last = raw[-1]
            health = board.health()
        _, err = proc.communicate()
        wall = time.monotonic() - t0
    out: dict[str, float | int | str] = dict(health.counters)
    out.update(sim_s=sim_s, wall_s=round(wall, 1), last_board_s=(last.board_us * 1e-6 if last else 0.0))
    out["harness"] = err.strip().splitlines()[-1] if err.strip() else ""
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="clean-link run of the sensor-board driver against simavr")
    ap.add_argument("--sim-s", type=float, default=600.0, help="simulated seconds")
    ap.add_argument("--corrupt-ppm", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    res = run(a.sim_s, a.corrupt_ppm)
    text = json.dumps(res, indent=2)
    print(text)
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(text + "\n")
    clean = all(res[k] == 0 for k in ("crc_errors", "framing_errors", "seq_gaps", "lost_frames", "samples_lost"))
    if not a.corrupt_ppm and not clean:
        raise SystemExit("clean link showed errors")


if __name__ == "__main__":
    main()
