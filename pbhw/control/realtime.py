"""Process settings for a Python loop that must keep a 1 ms tick.

CPython's cyclic garbage collector runs when enough objects have been allocated, at an
arbitrary tick, and a collection can take far longer than a tick. A real-time inner loop
freezes the objects that exist when it starts and disables automatic collection while it
runs (nothing in the loop creates reference cycles), then restores the collector.

Optionally the loop also asks for a real-time scheduling priority (SCHED_FIFO), as
libfranka's control thread does: other processes then cannot preempt a tick. Without the
privilege (not root, no CAP_SYS_NICE / rtprio limit) it runs at normal priority and says so.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import os
from collections.abc import Iterator

log = logging.getLogger(__name__)


@contextlib.contextmanager
def realtime_loop(fifo_priority: int | None = None) -> Iterator[bool]:
    """Run the body with the cyclic garbage collector paused (restored on exit) and, if
    ``fifo_priority`` is given (1-99), under SCHED_FIFO at that priority when permitted.
    Yields whether the real-time priority was obtained."""
    was_enabled = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    previous: tuple[int, os.sched_param] | None = None
    got_rt = False
    if fifo_priority is not None and hasattr(os, "sched_setscheduler"):
        try:
            previous = (os.sched_getscheduler(0), os.sched_getparam(0))
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
            got_rt = True
        except (PermissionError, OSError) as exc:
            log.info("real-time priority not available (%s); running at normal priority", exc)
            previous = None
    try:
        yield got_rt
    finally:
        if previous is not None:
            os.sched_setscheduler(0, previous[0], previous[1])
        gc.unfreeze()
        if was_enabled:
            gc.enable()
