"""Training episodes through the evaluation's own trial protocol, and their reward.

Every training episode of every learned method is one trial of :mod:`pbhw.evaluation.protocol`
(seeded start in the start cube, safe move, reset check, the policy until success is held or
the time limit, retract), run by the same :class:`~pbhw.evaluation.trial_runner.TrialRunner` on a fresh
sim rig seeded for it, so what is trained is exactly what is evaluated. Training starts are
drawn with run seed ``TRAIN_SEED_OFFSET + seed``, disjoint from the evaluation's (run seed 0 by
default): a policy is never scored on a start it was trained on.

Reward (:class:`RewardConfig`), from the reward sensor and the measured motion:

    R = success_bonus · success + progress_weight · progress − time_cost_per_s · duration
        − accel_cost_per_m_s2 · mean_xyz(peak |ÿ|)

``progress`` is the highest task reading of the trial (cap / dial angle, breaker on) over the
success threshold, clipped to [0, 1]; ``duration`` is the time to success (or the whole policy
phase), ``peak |ÿ|`` the trial's filtered peak end-effector acceleration per axis (the
metrics of Table II). The time and acceleration costs are what make a learner prefer short,
smooth motions (Table II: blending shorter and smoother). :class:`StepReward` spreads the same
return over policy steps (progress increments and time cost as they happen, success and
acceleration terms at the end) for SAC; the per-step rewards of an episode sum to R except
that the decisions taken while a success is being held (``success_hold_s``) are charged time too.

REPS evaluates a batch of episodes per update: :meth:`EpisodeRunner.run_batch` runs them side by
side in ``workers`` processes (``spawn``, kept for the whole training). Each episode runs on a
fresh rig seeded for its index and its policy is copied when it is handed in, so the returns,
and so everything trained from them, are the same bit for bit for any number of workers.
"""

from __future__ import annotations

import copy
import math
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from pbhw.errors import ArmError, ConfigError, PbhwError
from pbhw.evaluation.protocol import (
    ProtocolConfig,
    TrialInterruptedError,
    TrialRecord,
    TrialSpec,
)
from pbhw.evaluation.trial_runner import TrialRunner
from pbhw.policy.interface import Policy
from pbhw.samples import RewardSample
from pbhw.tasks import SUCCESS_THRESHOLD, reward_progress

__all__ = [
    "TRAIN_SEED_OFFSET", "EpisodeResult", "EpisodeRunner", "RewardConfig", "StepReward", "run_training_episode",
]  # fmt: skip

_Sample = TypeVar("_Sample")

TRAIN_SEED_OFFSET = 10_000
"""Training episodes use run seed ``TRAIN_SEED_OFFSET + seed`` (evaluation: the run's seed)."""


@dataclass(frozen=True)
class RewardConfig:
    """Weights of the episode return (see the module docstring).

    Attributes:
        success_bonus: For a held success [-].
        progress_weight: For the best reading over the success threshold, in [0, 1] [-].
        time_cost_per_s: Per second of the policy phase (to success) [1/s].
        accel_cost_per_m_s2: Per m/s² of the mean over x, y, z of the peak acceleration [s²/m].
    """

    success_bonus: float = 1.0
    progress_weight: float = 1.0
    time_cost_per_s: float = 0.05
    accel_cost_per_m_s2: float = 0.05

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"reward.{name}", f"must be finite and >= 0, got {value}")

    def episode_return(self, success: bool, progress: float, duration_s: float, peak_accel_m_s2: Any) -> float:
        """R for one episode."""
        peak = float(np.mean(np.asarray(peak_accel_m_s2, dtype=float)))
        return float(
            self.success_bonus * float(success)
            + self.progress_weight * float(np.clip(progress, 0.0, 1.0))
            - self.time_cost_per_s * float(duration_s)
            - self.accel_cost_per_m_s2 * peak
        )


@dataclass(frozen=True)
class EpisodeResult:
    """One training episode.

    Attributes:
        index: Episode index (the trial index of its start).
        success: Held success read from the reward sensor.
        progress: Best reading / success threshold, in [0, 1].
        duration_s: Policy phase until success (or its end) [s].
        max_accel_m_s2: Filtered peak end-effector acceleration per axis (3,) [m/s²].
        cause: Why it failed ("" on success).
        ret: The return R.
        wall_s: Wall-clock time of the trial [s].
    """

    index: int
    success: bool
    progress: float
    duration_s: float
    max_accel_m_s2: tuple[float, float, float]
    cause: str
    ret: float
    wall_s: float

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


class _ObservedTrialRunner(TrialRunner):
    """The protocol's TrialRunner, unchanged, that also hands every reward reading it takes
    (as the task value) to ``on_reward`` and keeps the best one."""

    def __init__(self, *args: Any, on_reward: Callable[[float], None] | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.on_reward = on_reward
        self.best_value = -math.inf

    def _read_reward(self, now_s: float) -> RewardSample | None:
        sample = super()._read_reward(now_s)
        if sample is not None and self.phase == "policy":
            value = reward_progress(self.spec.task, sample)
            self.best_value = max(self.best_value, value)
            if self.on_reward is not None:
                self.on_reward(value)
        return sample


def progress_of(task: str, value: float) -> float:
    """A task reading (cap / dial angle [rad], breaker 1/0) as progress in [0, 1]."""
    return float(np.clip(value / SUCCESS_THRESHOLD[task], 0.0, 1.0)) if math.isfinite(value) else 0.0


@dataclass
class EpisodeRunner:
    """Runs training episodes of one task as evaluation trials (see the module docstring).

    Attributes:
        task: The task.
        seed: Training seed; episode i starts where evaluation trial i of run seed
            ``TRAIN_SEED_OFFSET + seed`` would.
        reward: The return's weights.
        protocol: The trial protocol (the evaluation's defaults).
        rig: ``"sim"`` or a sim rig config file.
        log_dir: Where the episodes' trial logs go (default: a temporary folder, deleted).
        eval_starts: Use the evaluation's starts (run seed ``seed``, as ``pbhw eval --seed``)
            instead of the training ones: for measuring a trained policy, never for training.
        workers: Processes :meth:`run_batch` runs a batch's episodes in (1: one after the other
            in this process). The results do not depend on it.
    """

    task: str
    seed: int = 0
    reward: RewardConfig = field(default_factory=RewardConfig)
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    rig: str = "sim"
    log_dir: str | None = None
    eval_starts: bool = False
    workers: int = 1

    def __post_init__(self) -> None:
        if self.workers < 1:
            raise ConfigError("train.workers", f"must be >= 1, got {self.workers}")

    def spec(self, index: int, method: str, log_path: str) -> TrialSpec:
        """The trial spec of episode ``index``."""
        return TrialSpec(
            task=self.task, method=method, ablation="all", index=index,
            run_seed=self.seed if self.eval_starts else TRAIN_SEED_OFFSET + self.seed,
            rig=self.rig, log_path=log_path, protocol=self.protocol,
        )  # fmt: skip

    def run(self, policy: Policy, index: int, on_reward: Callable[[float], None] | None = None) -> EpisodeResult:
        """Episode ``index`` with ``policy`` on a fresh sim rig; ``on_reward`` sees each reward
        reading of the policy phase (the task value) as it is taken."""
        from pbhw.rig import open_rig, resolve_config

        with tempfile.TemporaryDirectory(prefix="pbhw-train-") as tmp:
            log_path = str(Path(self.log_dir or tmp) / f"episode_{index:05d}.h5")
            spec = self.spec(index, policy.name, log_path)
            config = resolve_config(spec.rig, task=spec.task, seed=spec.trial_seed)
            if config.kind != "sim":
                raise PbhwError(f"training runs on a sim rig, got {config.kind!r} ({self.rig})")
            with open_rig(config=config) as rig:
                runner = _ObservedTrialRunner(rig, spec, policy, on_reward=on_reward)
                try:
                    record: TrialRecord = runner.run()
                except TrialInterruptedError:
                    raise
                except ArmError as exc:  # the arm could not even be recovered: a failed episode
                    return self._crashed(index, runner, exc)
        out = record.outcome
        progress = 1.0 if out.success else progress_of(self.task, runner.best_value)
        peak = tuple(float(a) for a in np.asarray(out.max_accel_m_s2, dtype=float))
        ret = self.reward.episode_return(out.success, progress, out.duration_s, peak)
        return EpisodeResult(
            index=index, success=bool(out.success), progress=progress, duration_s=float(out.duration_s),
            max_accel_m_s2=(peak[0], peak[1], peak[2]), cause=out.cause, ret=ret, wall_s=record.wall_s,
        )  # fmt: skip

    def run_batch(
        self, jobs: Sequence[tuple[int, _Sample]], policy_for: Callable[[_Sample], Policy]
    ) -> Iterator[tuple[EpisodeResult, Policy]]:
        """For each (index, sample) of ``jobs``, episode ``index`` with ``policy_for(sample)``,
        run in :attr:`workers` processes; yields (result, the policy as the episode left it)
        in the order of ``jobs``, each as soon as it and those before it are done (so a
        caller can checkpoint after every episode). Each policy is copied as soon as it is
        built, so ``policy_for`` may set the sample's parameters on one shared object and
        return it. An arm error that escapes the trial protocol is a failed episode
        (:func:`run_training_episode`)."""
        runs = [(int(index), copy.deepcopy(policy_for(sample))) for index, sample in jobs]
        if _RAY_ADDRESS is not None and runs:
            return _ray_batch(self, runs, _RAY_ADDRESS)
        if self.workers == 1 or len(runs) < 2:
            return ((run_training_episode(self, policy, index), policy) for index, policy in runs)
        pool = _episode_pool(self.workers)
        futures = [pool.submit(_pool_episode, self, policy, index) for index, policy in runs]
        return _in_order(futures, self.workers)

    def _crashed(self, index: int, runner: _ObservedTrialRunner, exc: Exception) -> EpisodeResult:
        """An episode whose trial ended in an arm error the protocol could not recover from
        (e.g. a reflex again and again while still pressed into the part): a failure that
        took the whole time limit, cause ``crash``."""
        progress = progress_of(self.task, runner.best_value)
        duration = self.protocol.time_limit_s
        ret = self.reward.episode_return(False, progress, duration, (0.0, 0.0, 0.0))
        return EpisodeResult(index, False, progress, duration, (0.0, 0.0, 0.0), "crash", ret, 0.0)


def run_training_episode(runner: EpisodeRunner, policy: Policy, index: int) -> EpisodeResult:
    """``runner.run(policy, index)``, with an arm error that escapes the trial protocol's own
    recovery (e.g. a reflex again on every recovery while the finger is jammed in the part)
    scored as a failed episode (return −1, cause ``arm_error``) instead of ending training."""
    try:
        return runner.run(policy, index)
    except ArmError as exc:
        print(f"[pbhw train] episode {index}: unrecovered arm error, scored as a failure ({exc})", file=sys.stderr)
        return EpisodeResult(index, False, 0.0, 0.0, (0.0, 0.0, 0.0), "arm_error", -1.0, 0.0)


_RAY_ADDRESS: str | None = None


def use_ray(address: str | None) -> None:
    """Run the episodes of every :meth:`EpisodeRunner.run_batch` of this process on the Ray
    cluster at ``address`` (``HOST:PORT``; ``pbhw train --ray``), None: in local processes. The
    results are the same either way (each episode is seeded by its index)."""
    global _RAY_ADDRESS
    _RAY_ADDRESS = address


def _ray_episode(runner: EpisodeRunner, policy: Policy, index: int) -> tuple[EpisodeResult, Policy]:
    """A batch's episode on a Ray worker (its safety log quiet, as in a local worker)."""
    from pbhw.evaluation.trial_dispatch import quiet_safety_log

    quiet_safety_log()
    return run_training_episode(runner, policy, index), policy


def _ray_batch(
    runner: EpisodeRunner, runs: list[tuple[int, Policy]], address: str
) -> Iterator[tuple[EpisodeResult, Policy]]:
    from pbhw.evaluation.trial_dispatch import connect_ray

    ray = connect_ray(address)
    remote = ray.remote(_ray_episode)
    refs = [remote.remote(runner, policy, index) for index, policy in runs]
    try:
        for ref in refs:
            yield ray.get(ref)
    except BaseException:
        for ref in refs:
            ray.cancel(ref)
        raise


_POOLS: dict[int, ProcessPoolExecutor] = {}
"""The worker pools of this process by size, started on first use and kept (a worker's start,
its imports, costs seconds; a REPS update's batch takes tens)."""


def _pool_init(parent_pid: int, workers: int) -> None:
    from pbhw.evaluation.trial_dispatch import _worker_init

    _worker_init(None, parent_pid, workers)  # dies with the trainer; Ctrl-C is the trainer's to handle


def _episode_pool(workers: int) -> ProcessPoolExecutor:
    import multiprocessing
    import os

    pool = _POOLS.get(workers)
    if pool is None:
        ctx = multiprocessing.get_context("spawn")
        pool = _POOLS[workers] = ProcessPoolExecutor(
            workers, mp_context=ctx, initializer=_pool_init, initargs=(os.getpid(), workers)
        )
    return pool


def _pool_episode(runner: EpisodeRunner, policy: Policy, index: int) -> tuple[EpisodeResult, Policy]:
    """A worker's episode: the result and the policy as the episode left it (e.g. its probe)."""
    return run_training_episode(runner, policy, index), policy


def _in_order(
    futures: list[Future[tuple[EpisodeResult, Policy]]], workers: int
) -> Iterator[tuple[EpisodeResult, Policy]]:
    try:
        for future in futures:
            yield future.result()
    except BaseException:
        for future in futures:
            future.cancel()
        pool = _POOLS.pop(workers, None)  # a broken or interrupted pool is not reused
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)
        raise


class StepReward:
    """The episode return spread over policy steps (see the module docstring): each call of
    :meth:`step` returns the progress gained since the last call minus the time cost of the
    elapsed time; :meth:`final` the rest of R once the episode's outcome is known."""

    def __init__(self, task: str, config: RewardConfig) -> None:
        self.task = task
        self.config = config
        self._best = 0.0
        self._credited = 0.0

    def observe(self, value: float) -> None:
        """A reward reading (task value) was taken."""
        self._best = max(self._best, progress_of(self.task, value))

    def step(self, dt_s: float) -> float:
        gained = self._best - self._credited
        self._credited = self._best
        return float(self.config.progress_weight * gained - self.config.time_cost_per_s * dt_s)

    def final(self, result: EpisodeResult, dt_s: float) -> float:
        """The last step's reward: progress and time as in :meth:`step` (to the episode's
        progress), plus the success bonus, minus the acceleration cost."""
        self._best = max(self._best, result.progress)
        r = self.step(dt_s)
        peak = float(np.mean(result.max_accel_m_s2))
        return float(r + self.config.success_bonus * float(result.success) - self.config.accel_cost_per_m_s2 * peak)


def episode_progress(label: str) -> Any:
    """A progress bar on stderr for (episodes done, total, last result) callbacks."""
    t0 = time.perf_counter()

    def show(done: int, total: int, result: Any) -> None:
        width = 24
        fill = round(width * done / max(total, 1))
        tail = (
            "" if result is None else f" last: {'ok' if result.success else result.cause or 'fail'} R={result.ret:.2f}"
        )
        end = "\n" if done >= total else ""
        bar = f"[{'#' * fill}{'.' * (width - fill)}]"
        print(f"\r{label} {bar} {done}/{total} {time.perf_counter() - t0:.0f}s{tail}   ", end=end, file=sys.stderr)

    return show
