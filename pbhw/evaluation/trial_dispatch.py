"""Runs a list of sim or bench trials for ``pbhw eval``: in this process, in a pool of worker
processes (``spawn``; each opens its own rig per trial), or on a Ray cluster with the same trial
function; each finished trial's record goes to a callback as it comes. Ctrl-C (or SIGTERM) sets
a stop flag every running trial checks each tick: the arm is braked, the interrupted trial is not
recorded, and the run reports it was interrupted.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Protocol

from pbhw.errors import PbhwError
from pbhw.evaluation.manifest import EvalConfig
from pbhw.evaluation.protocol import TrialInterruptedError, TrialRecord, TrialSpec
from pbhw.evaluation.trial_runner import run_sim_trial, run_trial
from pbhw.render_threads import set_render_threads


class StopFlag(Protocol):
    def is_set(self) -> bool: ...

    def set(self) -> None: ...


def quiet_safety_log() -> None:
    """Safety interventions go to the trial logs; keep them off the terminal during a run."""
    logging.getLogger("pbhw.control.safety").setLevel(logging.ERROR)


# -- workers ----------------------------------------------------------------------------------

_WORKER_STOP: Any = None


def _die_with_parent(parent_pid: int) -> None:
    """Linux: SIGKILL this worker when the main process dies (e.g. it was SIGKILLed), so an
    orphaned worker never finishes a trial behind the back of the run that resumes it."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    PR_SET_PDEATHSIG = 1
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    if os.getppid() != parent_pid:  # the parent died before the request took effect
        os._exit(1)


def _worker_init(stop: Any, parent_pid: int, workers: int) -> None:
    """Worker process setup: the main process decides about Ctrl-C and sets ``stop``; Mesa's
    software renderer gets the worker's share of the cores (:mod:`pbhw.render_threads`)."""
    global _WORKER_STOP
    _die_with_parent(parent_pid)
    set_render_threads(workers)
    for sig in STOP_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)
    quiet_safety_log()
    _WORKER_STOP = stop


def _worker_trial(spec: TrialSpec) -> TrialRecord | None:
    """The trial function in a worker: None when interrupted (nothing recorded)."""
    try:
        return run_sim_trial(spec, _WORKER_STOP)
    except TrialInterruptedError:
        return None


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
"""Signals that stop a run as Ctrl-C does: braking the arm, the interrupted trial not recorded."""


@contextmanager
def _sigint_sets(stop: StopFlag) -> Iterator[None]:
    """While inside, Ctrl-C or SIGTERM sets ``stop`` (a second one raises KeyboardInterrupt)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()
        name = signal.Signals(signum).name
        print(f"\npbhw eval: {name}: stopping (braking the arm); Ctrl-C again to force", file=sys.stderr)

    previous = {sig: signal.signal(sig, handler) for sig in STOP_SIGNALS}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


ProgressFn = Callable[[TrialRecord], None]


def _run_local(specs: list[TrialSpec], stop: threading.Event, on_done: ProgressFn, bench: bool,
               config: EvalConfig) -> bool:  # fmt: skip
    """In this process; returns False when interrupted."""
    if not bench:
        for spec in specs:
            try:
                on_done(run_sim_trial(spec, stop))
            except TrialInterruptedError:
                return False
        return True
    from pbhw.rig import open_rig

    with open_rig(config.rig) as rig:
        for spec in specs:
            rig_task = rig.config.task
            if rig_task != spec.task:
                raise PbhwError(f"the bench rig is set up for task {rig_task!r}; run --task {rig_task} on it")
            try:
                record = run_trial(rig, spec, None, stop)
            except TrialInterruptedError:
                return False
            on_done(record)
            if not record.arm_recovered:
                raise PbhwError(
                    f"trial {spec.key}: the arm could not be recovered ({record.detail}); bring it back by hand "
                    f"(Desk: unlock, clear the error, free it from contact), then continue with "
                    f"`pbhw eval --resume {Path(spec.log_path).parents[4]}`"
                )
    return True


def _worker_warm_up() -> None:
    """Import what a trial needs (PyTorch, the simulator, sensing): seconds a worker spends once,
    overlapping the parent's checks when the pool is started early (:class:`WorkerPool`)."""
    import torch  # noqa: F401

    import pbhw.sensing.pipeline  # noqa: F401
    from pbhw.rig import prepare_rig

    prepare_rig("sim")


class WorkerPool:
    """Sim trial worker processes (``spawn``), started as soon as the pool is made: their start
    and imports run while the parent checks the run's inputs. ``close()`` stops them."""

    def __init__(self, workers: int) -> None:
        ctx = multiprocessing.get_context("spawn")
        self.workers = workers
        self.stop = ctx.Event()
        self.executor = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init,
                                            initargs=(self.stop, os.getpid(), workers))  # fmt: skip
        for _ in range(workers):
            self.executor.submit(_worker_warm_up)

    def close(self) -> None:
        self.executor.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> WorkerPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _run_pool(specs: list[TrialSpec], pool: WorkerPool, on_done: ProgressFn) -> bool:
    stop, workers = pool.stop, pool.workers
    interrupted = False
    with _sigint_sets(stop):
        pending: set[Future[TrialRecord | None]] = set()
        queue = list(specs)
        while queue or pending:
            while queue and len(pending) < workers and not stop.is_set():
                pending.add(pool.executor.submit(_worker_trial, queue.pop(0)))
            if not pending:
                break
            done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
            for fut in done:
                record = fut.result()
                if record is None:
                    interrupted = True
                else:
                    on_done(record)
            if stop.is_set():
                queue.clear()
                interrupted = True
    return not interrupted


def connect_ray(address: str) -> Any:
    """The ``ray`` module, connected to the cluster at ``address`` (``HOST:PORT``).

    Raises:
        PbhwError: Ray is not installed, or the cluster cannot be reached.
    """
    try:
        import ray
    except ImportError:
        raise PbhwError("--ray needs Ray, which is not installed: pip install 'pbhw[ray]'") from None
    try:
        ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise PbhwError(f"--ray {address}: cannot connect to the Ray cluster ({exc})") from exc
    return ray


def _ray_trial(spec: TrialSpec) -> TrialRecord | None:
    """The trial function on a Ray worker (its safety log quiet, as in a local worker)."""
    quiet_safety_log()
    return _worker_trial(spec)


def _run_ray(specs: list[TrialSpec], address: str, on_done: ProgressFn) -> bool:
    ray = connect_ray(address)
    remote = ray.remote(_ray_trial)
    refs = [remote.remote(spec) for spec in specs]
    interrupted = False
    try:
        while refs:
            done, refs = ray.wait(refs, num_returns=1)
            record = ray.get(done[0])
            if record is None:
                interrupted = True
            else:
                on_done(record)
    except KeyboardInterrupt:
        for ref in refs:
            ray.cancel(ref)
        return False
    return not interrupted


def run_trials(
    specs: list[TrialSpec],
    config: EvalConfig,
    on_done: ProgressFn,
    *,
    bench: bool,
    workers: int,
    ray_address: str | None,
    pool: WorkerPool | None = None,
) -> bool:
    """Run ``specs`` on the Ray cluster at ``ray_address``, else in ``workers`` processes (sim;
    ``pool`` if it was started already, else a new one), else one after the other in this
    process (the bench: on the run's one rig); ``on_done`` gets each record as it comes.
    Returns False when interrupted (Ctrl-C, SIGTERM)."""
    if not specs:
        return True
    if ray_address:
        return _run_ray(specs, ray_address, on_done)
    if workers > 1 and not bench:
        if pool is not None:
            return _run_pool(specs, pool, on_done)
        with WorkerPool(min(workers, len(specs))) as new_pool:
            return _run_pool(specs, new_pool, on_done)
    stop = threading.Event()
    with _sigint_sets(stop):
        return _run_local(specs, stop, on_done, bench, config)
