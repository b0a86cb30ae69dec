"""What a trial's log records about the rig's devices when it closes: the injected faults' windows
as events, each device's counters, the board's link outages (docs/evaluation_runs.md, "Injected
faults").
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

from pbhw.errors import DeviceError
from pbhw.evaluation.trial_log import TrialLogWriter
from pbhw.rig import Rig


def log_fault_windows(rig: Rig, log: TrialLogWriter, t0_s: float, t1_s: float) -> list[dict[str, Any]]:
    """Every injected fault's window within the trial [t0_s, t1_s] (rig time) as
    ``fault:start`` / ``fault:end`` events; returns the faults' settings (for the attrs)."""
    faults = rig.config.faults
    for f in faults:
        what = f"{f.device}:{f.kind} probability {f.probability}" + (
            f" delay {f.delay_s} s" if f.kind == "late" else ""
        )
        end_s = f.start_s + f.duration_s
        if f.start_s <= t1_s:
            log.event(max(t0_s, f.start_s), "fault:start", what)
        if end_s <= t1_s:
            log.event(end_s, "fault:end", what)
    return [asdict(f) for f in faults]


def device_counters(rig: Rig) -> dict[str, dict[str, int]]:
    """Each camera's and the arm's counters now (frames, dropped, frozen, ...), by device."""
    out: dict[str, dict[str, int]] = {}
    for name in ("arm", "finger_camera", "fixed_camera"):
        try:
            counters = getattr(rig, name).health().counters
        except DeviceError:
            continue
        out[name] = {k: int(v) for k, v in counters.items()}
    return out


def board_report(rig: Rig, log: TrialLogWriter) -> dict[str, int]:
    """The board's counters now; a driver's link outages (``outages()``) go to the events."""
    board = rig.board
    try:
        counters = board.health().counters
    except DeviceError:
        return {}
    outages = getattr(board, "outages", None)
    for o in outages() if callable(outages) else ():
        back = "not yet" if o.end_s is None else f"at {o.end_s:.3f} s"
        log.event(o.start_s, "board:outage", f"{o.reason}; readings back {back}")
    return {k: int(v) for k, v in counters.items()}
