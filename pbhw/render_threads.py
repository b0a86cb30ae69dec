"""Threads of Mesa's software rasterizer (llvmpipe, ``LP_NUM_THREADS``) for the sim cameras.

llvmpipe reads ``LP_NUM_THREADS`` when a process creates its first GL context, so it is set
before then: at ``import pbhw`` for a process on its own, and by each worker of a pool for its
share of the cores. With a share below three cores the renderer runs in the calling thread
(0): its helper threads spin after each frame and slow the work that follows more than they
speed the frame (measured in docs/experiments.md). A value you set yourself is kept.
"""

from __future__ import annotations

import os

_AUTO = "PBHW_LP_NUM_THREADS_AUTO"  # marks a value pbhw set (a worker recomputes it)
_USER_VALUE = None if os.environ.get(_AUTO) else os.environ.get("LP_NUM_THREADS")


def render_threads(workers: int) -> int:
    """llvmpipe threads for one of ``workers`` processes sharing this process's cores."""
    share = len(os.sched_getaffinity(0)) // max(1, workers)
    return share if share >= 3 else 0


def set_render_threads(workers: int) -> None:
    """Set ``LP_NUM_THREADS`` for this process (one of ``workers``), unless you set it."""
    if _USER_VALUE is not None:
        return
    os.environ["LP_NUM_THREADS"] = str(render_threads(workers))
    os.environ[_AUTO] = "1"
