"""The options of one training run (``pbhw train``), typed and checked when made.

The command line builds a :class:`TrainOptions`; the pipeline (:mod:`pbhw.learning.pipeline`)
takes nothing else. What a run trains is written under ``out``; what it reuses (skill sets, the
open_cap strategy a transfer takes over) is read from ``out`` and, where ``out`` has none, from
the shipped ``pbhw/policies``, which a run writes into only when ``out`` names it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from pbhw.errors import ConfigError

DEFAULT_OUT = Path("out/policies")
"""Where ``pbhw train`` writes skill sets and artifacts unless told otherwise."""
DEFAULT_WORK = Path("out/train")
"""Checkpoints of the learners (``--resume`` continues from them)."""
DEMOS_DIR = Path("out/demonstrations")
"""Where the scripted demonstrations are recorded (shared with ``pbhw train skills``)."""
TEACHERS = ("schedule", "rule")
"""The state blend's imitation teachers (:class:`pbhw.learning.state_blend_training.StateBlendConfig`)."""


def shipped_policies_dir() -> Path:
    """The shipped trained policies (``pbhw/policies``)."""
    from pbhw.policy.interface import default_policies_dir

    return default_policies_dir()


def resolve_workers(given: int | None, field_name: str = "train.workers") -> int:
    """``given`` worker processes (>= 1), or one per CPU this process may run on when None."""
    if given is None:
        from pbhw.evaluation.runner import default_workers

        return default_workers()
    if isinstance(given, bool) or not isinstance(given, int) or given < 1:
        raise ConfigError(field_name, f"must be an integer >= 1, got {given!r}")
    return given


@dataclass(frozen=True)
class TrainOptions:
    """One training run's settings; every field is checked on construction (a wrong one raises
    :class:`pbhw.errors.ConfigError` naming ``train.<field>`` and its range).

    Attributes:
        out: folder the run writes skill sets (``skills/``) and artifacts (``<method>/``) into.
        work: the learners' checkpoints.
        seed: seed of demonstrations, training starts and learners.
        episodes: the method's training episodes (None: its own default; REPS rounds up to
            whole batches).
        batch: episodes per REPS update (>= 2).
        check_trials: check episodes after training, on held-out training starts (>= 0).
        time_limit_s: policy time limit of a training episode [s].
        mask: blend-state: the s_t entries its network sees (None: the config's default).
        teacher: blend-state: ``schedule`` or ``rule`` (None: the config's default).
        resume: continue from the checkpoints in ``work``.
        workers: processes for REPS batches and checks (None: one per CPU).
        quiet: no progress bars or messages.
        shipped: where inputs missing from ``out`` are read from (None: nowhere; they are trained).
    """

    out: Path = DEFAULT_OUT
    work: Path = DEFAULT_WORK
    seed: int = 0
    episodes: int | None = None
    batch: int = 8
    check_trials: int = 10
    time_limit_s: float = 10.0
    mask: str | None = None
    teacher: str | None = None
    resume: bool = False
    workers: int | None = None
    quiet: bool = False
    shipped: Path | None = field(default_factory=shipped_policies_dir)

    def __post_init__(self) -> None:
        object.__setattr__(self, "out", Path(self.out))
        object.__setattr__(self, "work", Path(self.work))
        if self.shipped is not None:
            object.__setattr__(self, "shipped", Path(self.shipped))
        for name in ("seed", "batch", "check_trials"):
            if isinstance(getattr(self, name), bool) or not isinstance(getattr(self, name), int):
                raise ConfigError(f"train.{name}", f"must be an integer, got {getattr(self, name)!r}")
        if self.episodes is not None and (not isinstance(self.episodes, int) or self.episodes < 1):
            raise ConfigError("train.episodes", f"must be >= 1, got {self.episodes}")
        if self.batch < 2:
            raise ConfigError("train.batch", f"REPS needs at least 2 episodes per update, got {self.batch}")
        if self.check_trials < 0:
            raise ConfigError("train.check_trials", f"must be >= 0, got {self.check_trials}")
        if not (isinstance(self.time_limit_s, int | float) and math.isfinite(self.time_limit_s)) or (
            self.time_limit_s <= 0
        ):
            raise ConfigError("train.time_limit_s", f"must be a finite time > 0 s, got {self.time_limit_s!r}")
        if self.teacher is not None and self.teacher not in TEACHERS:
            raise ConfigError("train.teacher", f"must be one of {list(TEACHERS)}, got {self.teacher!r}")
        if self.workers is not None:
            resolve_workers(self.workers)

    @property
    def worker_count(self) -> int:
        """``workers``, or one per CPU this process may run on."""
        return resolve_workers(self.workers)

    def input_path(self, relative: str | Path) -> Path:
        """``out / relative`` where it exists, else the shipped one where that exists, else
        ``out / relative`` (for the caller to create)."""
        own = self.out / relative
        if own.exists() or self.shipped is None:
            return own
        shipped = self.shipped / relative
        return shipped if shipped.exists() else own

    @property
    def writes_shipped(self) -> bool:
        """Whether ``out`` is the shipped policies folder (named so explicitly)."""
        return self.shipped is not None and self.out.resolve() == self.shipped.resolve()


__all__ = ["DEFAULT_OUT", "DEFAULT_WORK", "DEMOS_DIR", "TEACHERS", "TrainOptions", "resolve_workers"]
