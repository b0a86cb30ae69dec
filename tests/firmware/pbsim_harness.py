"""Helpers of the firmware-in-the-loop tests: toolchain check and a runner of the simavr harness
(firmware/simavr/pbsim.c)."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import threading
from dataclasses import dataclass, field
from pathlib import Path

import pytest

FIRMWARE = Path(__file__).resolve().parents[2] / "firmware"
APT = "apt-get install gcc make gcc-avr avr-libc simavr libsimavr-dev"


def require_tools() -> None:
    """Skip (fail under CI) with the Debian packages to install when the toolchain is missing."""
    missing = [t for t in ("avr-gcc", "gcc", "make") if shutil.which(t) is None]
    if not Path("/usr/include/simavr/sim_avr.h").exists():
        missing.append("libsimavr-dev headers")
    if not Path("/usr/include/simavr/avr/avr_mcu_section.h").exists():
        missing.append("simavr's avr_mcu_section.h")
    if missing:
        msg = f"firmware tests need {', '.join(missing)}; install the Debian packages: {APT}"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)


@dataclass(frozen=True)
class FirmwareBuild:
    elf: Path
    elf_v2: Path
    pbsim: Path


@dataclass
class Harness:
    """One running pbsim process (see firmware/simavr/pbsim.c)."""

    proc: subprocess.Popen[str]
    link: Path
    clock0_s: float
    ptys: list[str] = field(default_factory=list)
    stderr: list[str] = field(default_factory=list)
    _threads: list[threading.Thread] = field(default_factory=list)

    def pull_cable(self) -> None:
        self.proc.send_signal(signal.SIGUSR1)

    def stop(self) -> str:
        """Terminate; returns the harness's stderr (its summary line)."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for t in self._threads:
            t.join(timeout=5)
        return "".join(self.stderr)

    def stop_lag_s(self) -> float:
        """Terminate a real-time harness; returns how far [s] simulated time fell behind the
        wall clock at most (the machine was busy): timing bounds must allow for it."""
        return float(self.stop().split("max lag of simulated behind wall time")[1].split()[0]) * 1e-3

    def counter(self, name: str) -> int:
        """A number from the summary line, e.g. counter('corrupted')."""
        text = "".join(self.stderr)
        i = text.rindex(name)
        return int(text[i + len(name) :].split()[0].strip(",)"))


def start_harness(
    pbsim: Path, elf: Path, link: Path, script: str, tmp: Path, *, realtime: bool = True, extra: list[str] | None = None
) -> Harness:
    """Start pbsim on ``elf`` with a scripted-voltage ``script``, its pty linked at ``link``."""
    (tmp / "script.txt").write_text(script)
    args = [str(pbsim), "-s", str(tmp / "script.txt"), "-L", str(link), *(extra or [])]
    if realtime:
        args.append("-r")
    proc = subprocess.Popen([*args, str(elf)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stderr is not None
    clock0 = None
    line = ""
    for _ in range(20):
        line = proc.stdout.readline()
        if line.startswith("CLOCK "):
            clock0 = float(line.split()[1])
        if line.startswith("PTY ") or not line:
            break
    assert line.startswith("PTY ") and clock0 is not None, f"harness did not start: {line!r}"
    h = Harness(proc, link, clock0, ptys=[line.split()[1]])
    out, err = proc.stdout, proc.stderr

    def pump_out() -> None:
        for ln in out:
            if ln.startswith("PTY "):
                h.ptys.append(ln.split()[1])

    def pump_err() -> None:
        for ln in err:
            h.stderr.append(ln)

    for fn in (pump_out, pump_err):
        t = threading.Thread(target=fn, daemon=True)
        t.start()
        h._threads.append(t)
    return h


