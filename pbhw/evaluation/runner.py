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

The run's inputs and their digests: :mod:`pbhw.evaluation.run_inputs`; running the trials (in
this process, worker processes or on Ray, and the interrupts): :mod:`pbhw.evaluation.trial_dispatch`.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pbhw.config import check
from pbhw.errors import ConfigError, PbhwError
from pbhw.evaluation.manifest import MAX_TRIALS, EvalConfig, InjectedFault, RunDir
from pbhw.evaluation.protocol import ProtocolConfig, TrialRecord, TrialSpec
from pbhw.evaluation.run_inputs import (
    calibration_digests,
    check_inputs_unchanged,
    check_policies,
    policy_digests,
    resolved_rig_config,
    rig_digest,
)
from pbhw.evaluation.trial_dispatch import WorkerPool, quiet_safety_log, run_trials
from pbhw.policy.interface import PAPER_METHODS, check_method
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
        rig_digest=rig_digest(rig_json),
        calibration_digests=calibration_digests(calibration_dir),
        code_digest=source_digest(),
    )


def _rig_kind(config: EvalConfig) -> str:
    from pbhw.rig import resolve_config

    return resolve_config(config.rig).kind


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


def _reopen(resume: str | Path, config: EvalConfig | None) -> RunDir:
    """The run directory ``resume`` to continue; ``config``, if given, must be its run, and the
    run's inputs must not have changed since it started."""
    from pbhw.evaluation.manifest import RunDirError

    run = RunDir.open(Path(resume))
    if config is not None and config.fingerprint != run.config.fingerprint:
        raise RunDirError(f"{resume} holds a different run than the options given; resume it without them")
    check_inputs_unchanged(run, resume)
    return run


def _placement(config: EvalConfig, workers: int | None, ray_address: str | None) -> tuple[bool, int]:
    """Whether the run is on the bench rig, and the worker processes it runs its trials in
    (``workers`` None: one per CPU on the sim rig; the bench runs one trial at a time)."""
    bench = _rig_kind(config) != "sim"
    if workers is None:
        workers = 1 if bench else default_workers()
    if bench and (workers > 1 or ray_address):
        raise ConfigError("workers", "the bench rig runs one trial at a time (no --workers/--ray)")
    return bench, workers


def _trials_left(
    run: RunDir, config: EvalConfig, quiet: bool, print_fn: Callable[[str], None]
) -> tuple[list[TrialSpec], set[str], list[TrialSpec], int]:
    """The run's trials, the keys of those finished before (a log that fails its check is set
    aside, reported, and redone), those still to run, and the successes among the finished."""
    from pbhw.evaluation.trial_log import read_trial_attrs

    before = len(run.set_aside)
    done = run.completed()
    for aside in run.set_aside[before:]:
        print_fn(f"pbhw eval: {aside.key}: {aside.reason}; moved to {aside.moved_to}, to be redone")
    specs = config.specs(run.path)
    todo = [s for s in specs if s.key not in done]
    successes = sum(bool(read_trial_attrs(s.log_path)["success"]) for s in specs if s.key in done)
    if done and not quiet:
        print_fn(f"pbhw eval: resuming {run.path}: {len(done)}/{len(specs)} trials kept, {len(todo)} to run")
    return specs, done, todo, successes


def _print_rows(
    rows: list[dict[str, Any]], files: dict[str, Path], wall_s: float, print_fn: Callable[[str], None]
) -> None:
    """The terminal summary: each results.json row (successes, Wilson interval, durations [s]),
    then the files written and the wall time ``wall_s`` [s]."""
    for r in rows:
        lo, hi = r["wilson95"]
        ok_s = r["success_duration_mean_s"]
        print_fn(
            f"{r['task']:>12} {r['method']:>11} {r['ablation']:>8}: {r['successes']}/{r['trials']} "
            f"[{lo:.2f}, {hi:.2f}]  duration {r['duration_mean_s']:.2f} ± {r['duration_std_s']:.2f} s"
            + ("" if ok_s is None else f", {ok_s:.2f} s over successes")
        )
    print_fn(f"wrote {files['results']}, {files['report']} and {len(files) - 2} plots ({wall_s:.1f} s)")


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
    if workers is not None and workers < 1:
        raise ConfigError("workers", f"must be >= 1, got {workers}")
    if not logging.getLogger().isEnabledFor(logging.DEBUG):
        quiet_safety_log()
    run: RunDir | None = None
    if resume is not None:
        run = _reopen(resume, config)
        config = run.config
    elif config is None or out_dir is None:
        raise ConfigError("out", "a new run needs a config and an output directory")
    bench, workers = _placement(config, workers, ray_address)
    planned = len(config.specs(Path(resume if resume is not None else out_dir)))  # type: ignore[arg-type]
    # Sim workers start now: their start-up (seconds of imports) overlaps the checks below.
    pool = WorkerPool(min(workers, planned)) if min(workers, planned) > 1 and not bench and not ray_address else None
    try:
        return _evaluate(config, out_dir, run, bench, workers, ray_address, pool, quiet, plots, print_fn)
    finally:
        if pool is not None:
            pool.close()


def _evaluate(
    config: EvalConfig,
    out_dir: str | Path | None,
    run: RunDir | None,
    bench: bool,
    workers: int,
    ray_address: str | None,
    pool: WorkerPool | None,
    quiet: bool,
    plots: bool,
    print_fn: Callable[[str], None],
) -> EvalSummary:
    """:func:`run_evaluation` once its inputs are resolved (``run``: the reopened run directory
    when resuming)."""
    from pbhw.evaluation.report import write_all

    check_policies(config)
    created = False
    if run is None:
        assert out_dir is not None
        run = RunDir.create(Path(out_dir), config, rig_config=resolved_rig_config(config.rig, ()))
        created = True
    specs, done, todo, successes = _trials_left(run, config, quiet, print_fn)
    wall0 = time.perf_counter()
    progress = _Progress(len(specs), len(done), successes, quiet)

    def on_done(record: TrialRecord) -> None:
        run.record(record.key, record.log_path)
        progress.update(record)

    try:
        with progress:
            completed = run_trials(
                todo, config, on_done, bench=bench, workers=workers, ray_address=ray_address, pool=pool
            )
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
        _print_rows(rows, files, wall, print_fn)
    return EvalSummary(run.path, rows, files, len(todo), wall)
