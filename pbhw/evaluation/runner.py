"""``pbhw eval``: the evaluation runner (paper sections IV-V), on the sim or the bench rig.

For every task x method x ablation it runs ``trials`` trials of the protocol
(:mod:`pbhw.evaluation.protocol`), each logged durably to its own HDF5 file in the run directory
(:mod:`pbhw.evaluation.manifest`), and then writes results.json, report.md and the plots
(:mod:`pbhw.evaluation.report`).

* **Determinism**: a trial depends only on (run seed, trial index, task, method, ablation):
  in sim each trial gets a fresh rig seeded for it, so ``--workers 1`` and ``--workers N``
  give identical results, and a resumed run gives the results of an uninterrupted one.
* **Parallelism**: sim trials run in ``workers`` processes (``spawn``; each opens its own
  rig per trial), or on a Ray cluster (``ray_address``) with the same trial function. The
  bench rig runs one trial at a time on one rig.
* **Interrupts**: Ctrl-C (or SIGTERM) sets a stop flag every running trial checks each tick; the arm is
  braked through the safety layer, the interrupted trial is not recorded, and
  :class:`EvalInterruptedError` is raised; ``--resume DIR`` continues the run.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from pbhw.config import check
from pbhw.errors import ConfigError, PbhwError
from pbhw.evaluation.manifest import MAX_TRIALS, EvalConfig, InjectedFault, RunDir
from pbhw.evaluation.protocol import ProtocolConfig, TrialInterruptedError, TrialRecord, TrialSpec
from pbhw.evaluation.trial_runner import run_sim_trial, run_trial
from pbhw.policy.interface import PAPER_METHODS, artifact_paths, check_method, default_policies_dir, load_policy
from pbhw.provenance import source_digest
from pbhw.rig_config import FAULT_DEVICES, FAULT_KINDS, FaultConfig
from pbhw.sensing.blending_state import AblationMask
from pbhw.tasks import TASKS

__all__ = [
    "EvalConfig",
    "EvalInterruptedError",
    "EvalSummary",
    "make_config",
    "parse_fault",
    "run_evaluation",
]


class EvalInterruptedError(PbhwError):
    """The run was interrupted (Ctrl-C); the arm was stopped; the run can be resumed."""

    def __init__(self, run_dir: Path, done: int, total: int) -> None:
        super().__init__(
            f"interrupted after {done}/{total} trials; the arm was braked to a stop. "
            f"Continue with `pbhw eval --resume {run_dir}`"
        )
        self.run_dir = run_dir


@dataclass(frozen=True)
class EvalSummary:
    """What a completed run produced.

    Attributes:
        run_dir: The run directory.
        rows: The rows of results.json.
        files: Written files by name (results, report, plots).
        ran: Trials run by this invocation (the others were kept from before).
        wall_s: Wall time of this invocation [s].
    """

    run_dir: Path
    rows: list[dict[str, Any]]
    files: dict[str, Path]
    ran: int
    wall_s: float


class StopFlag(Protocol):
    def is_set(self) -> bool: ...

    def set(self) -> None: ...


FAULT_SYNTAX = "TRIAL:DEVICE:KIND[:START_S[:DURATION_S]][:probability=P][:delay_s=D]"


def parse_fault(text: str) -> InjectedFault:
    """A ``--fault``: ``TRIAL:DEVICE:KIND[:START_S[:DURATION_S]][:probability=P][:delay_s=D]``
    (times in seconds of rig time from the trial's start), e.g. ``1:arm:reflex:2.5``,
    ``0:board:disconnect:2.0:0.5`` or ``0:finger_camera:late:2.0:1.0:delay_s=0.05``.

    Every field is validated here (ranges, and ``late`` needs a ``delay_s`` > 0); whether the
    kind applies to the device on the run's rig is checked by :func:`make_config`.
    """
    head, options = [], {}
    for part in text.split(":"):
        if "=" in part:
            key, _, value = part.partition("=")
            if key not in ("probability", "delay_s"):
                raise ConfigError("fault", f"{text!r}: unknown parameter {key!r}; valid: probability, delay_s")
            options[key] = value
        elif options:
            raise ConfigError("fault", f"{text!r}: positional fields come before key=value ones ({FAULT_SYNTAX})")
        else:
            head.append(part)
    if not 3 <= len(head) <= 5:
        raise ConfigError("fault", f"{text!r}: expected {FAULT_SYNTAX}")
    try:
        trial = int(head[0])
        numbers = {
            "start_s": float(head[3]) if len(head) > 3 else 0.0,
            "duration_s": float(head[4]) if len(head) > 4 else 1e9,
            **{k: float(v) for k, v in options.items()},
        }
    except ValueError:
        raise ConfigError("fault", f"{text!r}: TRIAL must be an integer, times and parameters numbers") from None
    if trial < 0:
        raise ConfigError("fault", f"{text!r}: TRIAL must be >= 0, got {trial}")
    if head[1] not in FAULT_DEVICES:
        raise ConfigError("fault", f"{text!r}: device must be one of {list(FAULT_DEVICES)}")
    if head[2] not in FAULT_KINDS:
        raise ConfigError("fault", f"{text!r}: kind must be one of {list(FAULT_KINDS)}")
    fault = FaultConfig(device=head[1], kind=head[2], **numbers)
    try:
        check(fault)
    except ConfigError as exc:
        raise ConfigError(f"fault.{exc.field}", f"{text!r}: {str(exc).split(': ', 1)[1]}") from None
    if fault.kind == "late" and fault.delay_s <= 0.0:
        raise ConfigError("fault.delay_s", f"{text!r}: a late fault needs delay_s > 0 (e.g. ...:delay_s=0.05)")
    if fault.kind != "late" and "delay_s" in options:
        raise ConfigError("fault.delay_s", f"{text!r}: delay_s applies to late faults only")
    return InjectedFault(trial, fault)


def _expand(values: list[str] | tuple[str, ...], every: tuple[str, ...], what: str) -> tuple[str, ...]:
    out: list[str] = []
    for v in values:
        for item in every if v == "all" else (v,):
            if item not in out:
                out.append(item)
    if not out:
        raise ConfigError(what, "at least one is needed")
    return tuple(out)


def make_config(
    *,
    rig: str = "sim",
    tasks: list[str] | tuple[str, ...] = ("open_cap",),
    methods: list[str] | tuple[str, ...] = ("blend-state",),
    ablations: list[str] | tuple[str, ...] = ("all",),
    trials: int = 25,
    seed: int = 0,
    protocol: ProtocolConfig | None = None,
    faults: tuple[InjectedFault, ...] = (),
    policies_dir: str | None = None,
    calibration_dir: str | None = None,
) -> EvalConfig:
    """A validated run config (``all`` expands tasks and methods; masks are canonicalised).

    The rig config is resolved and validated here, with the faults applied, for every task:
    whatever a trial would refuse is refused before the run folder is made.

    Raises:
        ConfigError: unknown task, trial count out of range, bad mask, bad fault, a rig config
        or calibration folder that cannot be used; PolicyError: unknown method.
    """
    task_list = _expand(tasks, TASKS, "task")
    for t in task_list:
        if t not in TASKS:
            raise ConfigError("task", f"unknown task {t!r}; valid: {list(TASKS)} or 'all'")
    method_list = _expand(methods, PAPER_METHODS, "method")
    for m in method_list:
        check_method(m)
    if not 1 <= trials <= MAX_TRIALS:
        raise ConfigError("trials", f"must be in [1, {MAX_TRIALS}], got {trials}")
    if seed < 0:
        raise ConfigError("seed", f"must be >= 0, got {seed}")
    masks = tuple(dict.fromkeys(str(AblationMask.parse(a)) for a in ablations)) or ("all",)
    for f in faults:
        if not 0 <= f.trial < trials:
            raise ConfigError("fault", f"trial index {f.trial} is outside 0..{trials - 1}")
    rig_json = resolved_rig_config(str(rig), task_list, faults)
    return EvalConfig(
        rig=str(rig),
        tasks=task_list,
        methods=method_list,
        ablations=masks,
        trials=trials,
        seed=seed,
        protocol=protocol or ProtocolConfig(),
        faults=faults,
        policies_dir=policies_dir,
        calibration_dir=calibration_dir,
        policy_digests=policy_digests(task_list, method_list, policies_dir),
        rig_digest=_digest(json.dumps(rig_json, sort_keys=True).encode()),
        calibration_digests=calibration_digests(calibration_dir),
        code_digest=source_digest(),
    )


def _digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()[:16]


def resolved_rig_config(rig: str, tasks: tuple[str, ...], faults: tuple[InjectedFault, ...] = ()) -> dict[str, Any]:
    """The rig config a run's trials use (``rig`` resolved and validated, as a JSON-able dict),
    after checking it for every task with the injected faults applied (what each trial does)."""
    from pbhw.rig import check_rig_config, resolve_config

    config = resolve_config(rig)
    fault_configs = tuple(f.fault for f in faults)
    for task in tasks:
        trial_config = config.replace(task=task, faults=tuple(config.faults) + fault_configs)
        check_rig_config(trial_config)
    plain: dict[str, Any] = json.loads(json.dumps(dataclasses.asdict(config)))  # as the manifest holds it
    return plain


def calibration_digests(calibration_dir: str | None) -> tuple[tuple[str, str], ...]:
    """``(file name, sha256 prefix)`` of every file in the calibration folder (sorted)."""
    if calibration_dir is None:
        return ()
    folder = Path(calibration_dir)
    if not folder.is_dir():
        raise ConfigError("calibration", f"{folder} is not a folder of calibration files")
    return tuple((p.name, _digest(p.read_bytes())) for p in sorted(folder.iterdir()) if p.is_file())


def policy_digests(
    tasks: tuple[str, ...], methods: tuple[str, ...], policies_dir: str | None
) -> tuple[tuple[str, str], ...]:
    """``("method/task", sha256 prefix)`` of every existing policy artifact of the run (a missing
    one is reported by :func:`check_policies`; ``scripted`` has none)."""
    base = policies_dir or default_policies_dir()
    out = []
    for task in tasks:
        for method in methods:
            artifact, _ = artifact_paths(base, method, task)
            if method in PAPER_METHODS and artifact.is_file():
                out.append((f"{method}/{task}", hashlib.sha256(artifact.read_bytes()).hexdigest()[:16]))
    return tuple(out)


def check_inputs_unchanged(run: RunDir, where: str | Path) -> None:
    """Refuse to resume a run whose inputs changed since it started: the rig config's contents,
    the calibration files, the policy artifacts or the source code. The error names each."""
    config = run.config
    now = dataclasses.replace(
        config,
        policy_digests=policy_digests(config.tasks, config.methods, config.policies_dir),
        rig_digest=_digest(json.dumps(resolved_rig_config(config.rig, ()), sort_keys=True).encode()),
        calibration_digests=calibration_digests(config.calibration_dir),
        code_digest=source_digest(),
    )
    differences = []
    if now.rig_digest != config.rig_digest:
        keys = _changed_keys(run.rig_config, resolved_rig_config(config.rig, ()))
        differences.append(f"the rig config {config.rig} ({', '.join(keys) or 'contents'})")
    for what, old, new in (
        ("calibration files", config.calibration_digests, now.calibration_digests),
        ("policy artifacts", config.policy_digests, now.policy_digests),
    ):
        before, after = dict(old), dict(new)
        changed = sorted(k for k in before.keys() | after.keys() if before.get(k) != after.get(k))
        if changed:
            differences.append(f"the {what} ({', '.join(changed)})")
    if now.code_digest != config.code_digest:
        differences.append(f"the pbhw source code (the run started at commit {run.commit})")
    if differences:
        raise ConfigError(
            "resume",
            f"{where}: changed since the run started: {'; '.join(differences)}. Its finished trials belong to "
            "the old inputs: start a new run (another --out), or restore them to resume",
        )


def _changed_keys(old: dict[str, Any], new: dict[str, Any], prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two nested dicts, with old -> new values."""
    out = []
    for key in sorted(old.keys() | new.keys()):
        a, b = old.get(key), new.get(key)
        path = f"{prefix}{key}"
        if isinstance(a, dict) and isinstance(b, dict):
            out.extend(_changed_keys(a, b, path + "."))
        elif a != b:
            out.append(f"{path} {a!r} -> {b!r}")
    return out


def check_policies(config: EvalConfig) -> None:
    """Load every (method, task) policy once, so a missing or mismatched artifact is reported
    before any trial runs."""
    for task in config.tasks:
        for method in config.methods:
            load_policy(method, task, config.policies_dir)


def _rig_kind(config: EvalConfig) -> str:
    from pbhw.rig import resolve_config

    return resolve_config(config.rig).kind


def _quiet_safety_log() -> None:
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


def _worker_init(stop: Any, parent_pid: int) -> None:
    """Worker process setup: the main process decides about Ctrl-C and sets ``stop``."""
    global _WORKER_STOP
    _die_with_parent(parent_pid)
    for sig in STOP_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)
    _quiet_safety_log()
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


def _run_pool(specs: list[TrialSpec], workers: int, on_done: ProgressFn) -> bool:
    ctx = multiprocessing.get_context("spawn")
    stop = ctx.Event()
    interrupted = False
    with _sigint_sets(stop), ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init,
                                                 initargs=(stop, os.getpid())) as pool:  # fmt: skip
        pending: set[Future[TrialRecord | None]] = set()
        queue = list(specs)
        while queue or pending:
            while queue and len(pending) < workers and not stop.is_set():
                pending.add(pool.submit(_worker_trial, queue.pop(0)))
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


def _run_ray(specs: list[TrialSpec], address: str, on_done: ProgressFn) -> bool:
    try:
        import ray
    except ImportError:
        raise PbhwError("--ray needs Ray, which is not installed: pip install 'ray[default]'") from None
    ray.init(address=address, ignore_reinit_error=True)
    remote = ray.remote(_worker_trial)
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


class _Progress:
    """A rich progress bar with the live success count (or nothing when quiet)."""

    def __init__(self, total: int, already: int, successes: int, quiet: bool) -> None:
        self.successes = successes
        self.done = already
        self.total = total
        self._bar: Any = None
        if not quiet:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self._bar = Progress(
                TextColumn("[bold]pbhw eval[/bold]"), BarColumn(), MofNCompleteColumn(),
                TextColumn("{task.fields[status]}"), TimeElapsedColumn(), transient=False,
            )  # fmt: skip
            self._task = self._bar.add_task("eval", total=total, completed=already, status=self._status())

    def _status(self, last: str = "") -> str:
        return f"successes {self.successes}/{self.done}" + (f"  last: {last}" if last else "")

    def __enter__(self) -> _Progress:
        if self._bar is not None:
            self._bar.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._bar is not None:
            self._bar.stop()

    def update(self, record: TrialRecord) -> None:
        self.done += 1
        self.successes += int(record.outcome.success)
        if self._bar is not None:
            last = f"{record.key} {'ok' if record.outcome.success else record.outcome.cause}"
            self._bar.update(self._task, advance=1, status=self._status(last))


def _close_failed_run(run: RunDir, created: bool, status: str) -> None:
    """After an error: a run folder made by this call that holds no trial is removed (it only
    held the manifest); otherwise the manifest says what happened."""
    if created and not run.digests and not any(run.path.glob("trials/**/*.h5")):
        run.manifest_path.unlink(missing_ok=True)
        for folder in sorted((p for p in run.path.rglob("*") if p.is_dir()), reverse=True):
            if not any(folder.iterdir()):
                folder.rmdir()
        if not any(run.path.iterdir()):
            run.path.rmdir()
        return
    run.write_manifest(status)


def default_workers() -> int:
    """Sim worker processes by default: one per CPU this process may run on."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


def run_evaluation(
    config: EvalConfig | None = None,
    out_dir: str | Path | None = None,
    *,
    resume: str | Path | None = None,
    workers: int | None = None,
    ray_address: str | None = None,
    quiet: bool = False,
    plots: bool = True,
    print_fn: Callable[[str], None] = print,
) -> EvalSummary:
    """Run (or resume) an evaluation and write its reports.

    Args:
        config: The run (None with ``resume``: the run directory's own).
        out_dir: A new run directory (refused if it holds another run).
        resume: An existing run directory to continue; ``config``, if given, must match it.
        workers: Sim worker processes (1: in this process; None: one per CPU this process may
            use on the sim rig, 1 on the bench).
        ray_address: Run the trials on this Ray cluster instead.
        quiet: No progress bar.
        plots: Also write the plots.

    Raises:
        EvalInterruptedError: Ctrl-C; the run directory can be resumed.
    """
    from pbhw.evaluation.manifest import RunDirError
    from pbhw.evaluation.report import write_all
    from pbhw.evaluation.trial_log import read_trial

    if workers is not None and workers < 1:
        raise ConfigError("workers", f"must be >= 1, got {workers}")
    if not logging.getLogger().isEnabledFor(logging.DEBUG):
        _quiet_safety_log()
    created = False
    if resume is not None:
        run = RunDir.open(Path(resume))
        if config is not None and config.fingerprint != run.config.fingerprint:
            raise RunDirError(f"{resume} holds a different run than the options given; resume it without them")
        check_inputs_unchanged(run, resume)
        config = run.config
    else:
        if config is None or out_dir is None:
            raise ConfigError("out", "a new run needs a config and an output directory")
    check_policies(config)
    bench = _rig_kind(config) != "sim"
    if workers is None:
        workers = 1 if bench else default_workers()
    if bench and (workers > 1 or ray_address):
        raise ConfigError("workers", "the bench rig runs one trial at a time (no --workers/--ray)")
    if resume is None:
        assert out_dir is not None
        run = RunDir.create(Path(out_dir), config, rig_config=resolved_rig_config(config.rig, ()))
        created = True
    before = len(run.set_aside)
    done = run.completed()
    for aside in run.set_aside[before:]:
        print_fn(f"pbhw eval: {aside.key}: {aside.reason}; moved to {aside.moved_to}, to be redone")
    specs = config.specs(run.path)
    todo = [s for s in specs if s.key not in done]
    successes = sum(bool(read_trial(s.log_path)["attrs"]["success"]) for s in specs if s.key in done)
    if done and not quiet:
        print_fn(f"pbhw eval: resuming {run.path}: {len(done)}/{len(specs)} trials kept, {len(todo)} to run")
    wall0 = time.perf_counter()
    progress = _Progress(len(specs), len(done), successes, quiet)

    def on_done(record: TrialRecord) -> None:
        run.record(record.key, record.log_path)
        progress.update(record)

    try:
        with progress:
            if not todo:
                completed = True
            elif ray_address:
                completed = _run_ray(todo, ray_address, on_done)
            elif workers > 1 and not bench:
                completed = _run_pool(todo, min(workers, len(todo)), on_done)
            else:
                stop = threading.Event()
                with _sigint_sets(stop):
                    completed = _run_local(todo, stop, on_done, bench, config)
    except BaseException as exc:
        _close_failed_run(run, created, f"failed: {type(exc).__name__}: {exc}")
        raise
    if not completed:
        run.write_manifest("interrupted")
        raise EvalInterruptedError(run.path, progress.done, len(specs))
    run.verify()
    wall = time.perf_counter() - wall0
    files = write_all(run, plots=plots, wall_s=wall)
    run.write_manifest("complete")
    from pbhw.evaluation.report import results_rows

    rows = results_rows(run)
    if not quiet:
        for r in rows:
            lo, hi = r["wilson95"]
            ok_s = r["success_duration_mean_s"]
            print_fn(
                f"{r['task']:>12} {r['method']:>11} {r['ablation']:>8}: {r['successes']}/{r['trials']} "
                f"[{lo:.2f}, {hi:.2f}]  duration {r['duration_mean_s']:.2f} ± {r['duration_std_s']:.2f} s"
                + ("" if ok_s is None else f", {ok_s:.2f} s over successes")
            )
        print_fn(f"wrote {files['results']}, {files['report']} and {len(files) - 2} plots ({wall:.1f} s)")
    return EvalSummary(run.path, rows, files, len(todo), wall)
