"""Process settings for a Python loop that must keep a 1 ms tick.

CPython's cyclic garbage collector runs when enough objects have been allocated, at an
arbitrary tick, and a collection can take far longer than a tick. A real-time inner loop
freezes the objects that exist when it starts and disables automatic collection while it
runs (nothing in the loop creates reference cycles), then restores the collector.
"""

from __future__ import annotations

import contextlib
import gc
from collections.abc import Iterator


@contextlib.contextmanager
def realtime_loop() -> Iterator[None]:
    """Run the body with the cyclic garbage collector paused (restored on exit)."""
    was_enabled = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.unfreeze()
        if was_enabled:
            gc.enable()
