"""What every step of one training run shares: its options, its messages and progress bars, the
skill sets and demonstrations it reuses, the training-episode runner, the check after training
and the artifact with its provenance. The steps themselves: :mod:`pbhw.learning.pipeline`."""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pbhw.errors import ConfigError
from pbhw.learning.train_options import DEMOS_DIR, TrainOptions
from pbhw.tasks import SOURCE_TASK

if TYPE_CHECKING:
    from pbhw.learning.training_episode import EpisodeRunner
    from pbhw.policy.skill_set import SkillSet

Progress = Callable[[int, int, Any], None]
"""A progress callback the trainers call as (done, total, last result or None)."""


@contextmanager
def progress_bar(label: str, quiet: bool) -> Iterator[Progress]:
    """A rich progress bar over episodes with the live success count; yields the callback."""
    if quiet:
        yield lambda done, total, result: None
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    successes = [0, 0]
    with Progress(
        TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(), transient=False,
    ) as bar:  # fmt: skip
        job = bar.add_task(label, total=None, info="")

        def update(done: int, total: int, result: Any) -> None:
            if result is not None:
                successes[0] += int(result.success)
                successes[1] += 1
            info = f"successes {successes[0]}/{successes[1]}" if successes[1] else ""
            if result is not None:
                info += f"  last: {'ok' if result.success else result.cause} R={result.ret:+.2f}"
            bar.update(job, total=total, completed=done, info=info)

        yield update


def config_dict(cfg: Any) -> dict[str, Any]:
    """A config dataclass as the plain dict an artifact's provenance records."""
    return asdict(cfg)


def _same(policy: Any) -> Any:
    return policy


class TrainingRun:
    """One ``pbhw train`` run: its :class:`TrainOptions` and the services its steps share."""

    def __init__(self, options: TrainOptions) -> None:
        self.options = options

    def say(self, text: str) -> None:
        """A progress message on stderr (none when quiet)."""
        if not self.options.quiet:
            print(f"[pbhw train] {text}", file=sys.stderr)

    def progress(self, label: str) -> Any:
        """A progress bar context over episodes (:func:`progress_bar`)."""
        return progress_bar(label, self.options.quiet)

    # ---------------------------------------------------------------- inputs

    def skills(self, task: str) -> SkillSet:
        """The task's skill set: ``out``'s, else the shipped one, else trained into ``out``
        (open_cap's first for the other tasks, whose reach / adjust / contact it provides)."""
        from pbhw.learning.step_artifacts import train_skill_set
        from pbhw.policy.skill_set import load_skills

        opts = self.options
        path = opts.input_path(Path("skills") / f"{task}.pt")
        if not path.is_file():
            if task != SOURCE_TASK:
                self.skills(SOURCE_TASK)
            self.say(f"skills: training the {task} skill set into {path.parent}")
            train_skill_set(task, seed=opts.seed, demos_dir=DEMOS_DIR, skills_dir=path.parent,
                            workers=opts.worker_count)  # fmt: skip
        elif not path.is_relative_to(opts.out):
            self.say(f"skills: {opts.out / 'skills'} has no {task} skill set; using {path}")
        return load_skills(path, task)

    def demonstrations(self, task: str, who: str) -> Any:
        """The task's successful demonstrations in ``out/demonstrations/<task>``, recorded
        first (10, seeded) when there are none."""
        from pbhw.learning.demonstrator import record_demonstrations
        from pbhw.learning.recorded_demonstration import load_demonstrations

        demos_dir = DEMOS_DIR / task
        if not sorted(demos_dir.glob("demo_*.h5")):
            self.say(f"{who}: recording the {task} demonstrations into {demos_dir}")
            record_demonstrations(task, n=10, seed=self.options.seed, out_dir=demos_dir.parent)
        recorded = load_demonstrations(demos_dir)
        if not recorded:
            raise ConfigError(f"train.{who}", f"no successful demonstrations in {demos_dir}")
        return recorded

    def budget(self, default_iterations: int) -> tuple[int, int]:
        """(iterations, samples) for REPS: ``episodes`` split into batches of ``batch``."""
        samples = self.options.batch
        episodes = self.options.episodes
        iterations = default_iterations if episodes is None else max(1, math.ceil(episodes / samples))
        return iterations, samples

    def checkpoint(self, task: str, name: str) -> Path:
        """A learner's checkpoint file under ``work``."""
        return self.options.work / task / name

    # ---------------------------------------------------------------- episodes

    def runner(self, task: str) -> EpisodeRunner:
        """Training episodes of ``task`` through the evaluation's trial protocol."""
        from pbhw.evaluation.protocol import ProtocolConfig
        from pbhw.learning.training_episode import EpisodeRunner

        opts = self.options
        return EpisodeRunner(
            task, seed=opts.seed, protocol=ProtocolConfig(time_limit_s=opts.time_limit_s), workers=opts.worker_count
        )

    def check(self, policy: Any, task: str, first_index: int) -> dict[str, Any]:
        """Final metrics of ``policy``: ``check_trials`` episodes on training starts after the
        training ones (indices from ``first_index``)."""
        from pbhw.learning.training_episode import TRAIN_SEED_OFFSET

        runner = self.runner(task)
        n = self.options.check_trials
        results = []
        with self.progress(f"{policy.name} {task} check") as progress:
            progress(0, n, None)
            for result, _ in runner.run_batch([(first_index + i, policy) for i in range(n)], _same):
                results.append(result)
                progress(len(results), n, result)
        if not results:
            return {"check_trials": 0}
        ok = [r for r in results if r.success]
        last = first_index + len(results) - 1
        return {
            "check_trials": len(results),
            "check_starts": f"run seed {TRAIN_SEED_OFFSET + self.options.seed}, trials {first_index}..{last}",
            "check_success_rate": len(ok) / len(results),
            "check_duration_mean_s": float(np.mean([r.duration_s for r in ok])) if ok else math.nan,
            "check_max_accel_mean_m_s2": np.mean([r.max_accel_m_s2 for r in results], axis=0).round(4).tolist(),
            "check_causes": sorted({r.cause for r in results if r.cause}),
        }

    # ---------------------------------------------------------------- outputs

    def provenance(self, wall0: float, **extra: Any) -> dict[str, Any]:
        """An artifact's provenance: command, seed, commit, wall time and ``extra``."""
        from pbhw.provenance import git_commit, invocation

        return {"command": invocation(), "seed": self.options.seed, "commit": git_commit(),
                "wall_s": round(time.perf_counter() - wall0, 1), **extra}  # fmt: skip

    def write(self, method: str, task: str, payload: dict[str, Any], prov: dict[str, Any]) -> tuple[Path, Path]:
        """Write ``method``'s artifact for ``task`` into ``out``; returns (.pt, .json)."""
        from pbhw.policy.blend_policy import write_artifact

        return write_artifact(self.options.out, method, task, payload, prov)

    def finish(
        self, trained: Any, metrics: dict[str, Any], task: str, wall0: float, extra: dict[str, Any]
    ) -> dict[str, Any]:
        """Write a trained learner's artifact, curve and provenance; returns the provenance."""
        from pbhw.policy.no_blend import policy_state_dict

        method = trained.policy.name
        curve = trained.curve
        rates = curve.success_rate(10)
        training = {
            "episodes": trained.episodes,
            "training_wall_s": round(trained.wall_s, 1),
            "success_rate_last10": rates[-1] if rates else math.nan,
            "per_batch_success": [round(g[2], 3) for g in curve.group_success()],
            **{k: v for k, v in trained.extra.items() if isinstance(v, int | float | list)},
        }
        out = self.options.out
        files = [str(p.relative_to(out)) for p in curve.save(out / method / f"{task}.curve")]
        prov = self.provenance(wall0, training=training, final_metrics=metrics, curve=files, **extra)
        payload = policy_state_dict(trained.policy) if method == "no-blend" else trained.policy.state_dict()
        pt, meta = self.write(method, task, payload, prov)
        self.say(f"wrote {pt}, {meta} and the curve {files[0]}")
        return prov


__all__ = ["Progress", "TrainingRun", "config_dict", "progress_bar"]
