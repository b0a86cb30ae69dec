"""The evaluation run directory: its configuration, its manifest, and resuming it.

A run directory holds::

    manifest.json                 format, config (what defines the run), fingerprint, commit,
                                  the planned trials (key -> log path), status
    trials/<task>/<method>/<ablation>/trial_000.h5   one durable log per finished trial
    results.json, report.md, plots/*.png             written when the run completes

A trial counts as done when its final ``.h5`` exists and reads back (the logs are renamed
into place only after an fsync; see :mod:`pbhw.trial_log`); a leftover ``.h5.partial`` is the
interrupted trial, deleted and redone on resume. The fingerprint is a hash of the config, so
an output directory that holds a different run is refused. The config includes a digest of
every policy artifact the run uses: retrained policies are a different run (a new default
output folder), and resuming a run whose artifacts changed since it started is refused rather
than mixing trials of two policies.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pbhw.durable_file import write_text_durably
from pbhw.errors import PbhwError
from pbhw.eval_protocol import ProtocolConfig, TrialSpec, trial_key
from pbhw.provenance import git_commit
from pbhw.rig_config import FaultConfig
from pbhw.trial_log import PARTIAL_SUFFIX, TrialLogError, read_trial

MANIFEST = "manifest.json"
MANIFEST_FORMAT = "pbhw-eval-run"
MANIFEST_VERSION = 1


class RunDirError(PbhwError):
    """An output or resume directory cannot be used for the requested run."""


@dataclass(frozen=True)
class InjectedFault:
    """A mock fault injected into one trial index (of every group), for tests and drills.

    Attributes:
        trial: The trial index it applies to.
        fault: The fault; its times are seconds of rig time from the trial's start.
    """

    trial: int
    fault: FaultConfig


@dataclass(frozen=True)
class EvalConfig:
    """What defines an evaluation run (the fingerprinted part; workers are not in it).

    Attributes:
        rig: ``"sim"``, ``"bench"`` or a rig config file.
        tasks, methods, ablations: The groups (ablations as canonical mask strings).
        trials: Trials per group (>= 1).
        seed: The run seed.
        protocol: Protocol parameters.
        faults: Injected faults.
        policies_dir: Trained policies (None: the shipped ones).
        calibration_dir: Camera calibrations (None: sim ground truth).
        policy_digests: ``("method/task", sha256 prefix)`` of each policy artifact used.
    """

    rig: str
    tasks: tuple[str, ...]
    methods: tuple[str, ...]
    ablations: tuple[str, ...]
    trials: int
    seed: int
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    faults: tuple[InjectedFault, ...] = ()
    policies_dir: str | None = None
    calibration_dir: str | None = None
    policy_digests: tuple[tuple[str, str], ...] = ()

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> EvalConfig:
        try:
            return cls(
                rig=str(data["rig"]),
                tasks=tuple(data["tasks"]),
                methods=tuple(data["methods"]),
                ablations=tuple(data["ablations"]),
                trials=int(data["trials"]),
                seed=int(data["seed"]),
                protocol=ProtocolConfig(**data["protocol"]),
                faults=tuple(InjectedFault(int(f["trial"]), FaultConfig(**f["fault"])) for f in data["faults"]),
                policies_dir=data.get("policies_dir"),
                calibration_dir=data.get("calibration_dir"),
                policy_digests=tuple((str(k), str(v)) for k, v in data.get("policy_digests", ())),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise RunDirError(f"malformed run config in the manifest ({exc})") from exc

    @property
    def fingerprint(self) -> str:
        text = json.dumps(self.to_json(), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def groups(self) -> list[tuple[str, str, str]]:
        """(task, method, ablation) in report order."""
        return [(t, m, a) for t in self.tasks for m in self.methods for a in self.ablations]

    def specs(self, run_dir: Path) -> list[TrialSpec]:
        """Every planned trial, in order."""
        out = []
        for task, method, ablation in self.groups():
            for i in range(self.trials):
                out.append(
                    TrialSpec(
                        task=task,
                        method=method,
                        ablation=ablation,
                        index=i,
                        run_seed=self.seed,
                        rig=self.rig,
                        log_path=str(run_dir / trial_relpath(task, method, ablation, i)),
                        protocol=self.protocol,
                        faults=tuple(f.fault for f in self.faults if f.trial == i),
                        policies_dir=self.policies_dir,
                        calibration_dir=self.calibration_dir,
                    )
                )
        return out


def ablation_slug(ablation: str) -> str:
    """A file-name-safe form of a mask string (``b^f,f_c`` -> ``bf_f_c``)."""
    return re.sub(r"[^A-Za-z0-9_-]+", "_", ablation.replace("^", "")).strip("_") or "all"


def trial_relpath(task: str, method: str, ablation: str, index: int) -> Path:
    return Path("trials") / task / method / ablation_slug(ablation) / f"trial_{index:03d}.h5"


def write_json_atomic(path: Path, data: Any) -> None:
    """Write JSON to ``path`` via a temporary file, fsync and rename."""
    write_text_durably(path, json.dumps(data, indent=2, sort_keys=False) + "\n")


@dataclass
class RunDir:
    """A run directory and its manifest."""

    path: Path
    config: EvalConfig
    commit: str

    @property
    def manifest_path(self) -> Path:
        return self.path / MANIFEST

    def write_manifest(self, status: str) -> None:
        specs = self.config.specs(self.path)
        write_json_atomic(
            self.manifest_path,
            {
                "format": MANIFEST_FORMAT,
                "format_version": MANIFEST_VERSION,
                "fingerprint": self.config.fingerprint,
                "commit": self.commit,
                "status": status,
                "config": self.config.to_json(),
                "trials": {s.key: str(Path(s.log_path).relative_to(self.path)) for s in specs},
            },
        )

    @classmethod
    def create(cls, path: Path, config: EvalConfig) -> RunDir:
        """A new run in ``path``; refuses a directory that already holds a run."""
        if (path / MANIFEST).exists():
            other = read_manifest(path)
            if other.get("fingerprint") == config.fingerprint:
                raise RunDirError(f"{path} already holds this run; continue it with `pbhw eval --resume {path}`")
            raise RunDirError(
                f"{path} holds a different run (fingerprint {other.get('fingerprint')}, "
                f"{_describe(other.get('config', {}))}); choose another --out or --resume {path}"
            )
        if path.exists() and any(path.iterdir()):
            raise RunDirError(f"{path} is not empty and holds no pbhw run manifest; choose another --out")
        path.mkdir(parents=True, exist_ok=True)
        run = cls(path, config, git_commit())
        run.write_manifest("running")
        return run

    @classmethod
    def open(cls, path: Path) -> RunDir:
        """An existing run, to resume."""
        if not (path / MANIFEST).exists():
            raise RunDirError(f"{path} holds no pbhw run ({MANIFEST} not found)")
        data = read_manifest(path)
        config = EvalConfig.from_json(data.get("config", {}))
        if data.get("fingerprint") != config.fingerprint:
            raise RunDirError(f"{path / MANIFEST}: fingerprint does not match its config (edited by hand?)")
        return cls(path, config, str(data.get("commit", "unknown")))

    def completed(self) -> set[str]:
        """Keys of the trials whose final logs exist and read back; removes leftovers of an
        interrupted trial (``.h5.partial``) and unreadable logs, which are then redone."""
        done: set[str] = set()
        for partial in self.path.glob(f"trials/**/*{PARTIAL_SUFFIX}"):
            partial.unlink()
        for spec in self.config.specs(self.path):
            log = Path(spec.log_path)
            if not log.exists():
                continue
            try:
                attrs = read_trial(log)["attrs"]
            except TrialLogError:
                log.unlink()
                continue
            if trial_key(attrs["task"], attrs["method"], attrs["ablation"], int(attrs["trial"])) == spec.key:
                done.add(spec.key)
            else:
                log.unlink()
        return done


def read_manifest(path: Path) -> dict[str, Any]:
    try:
        data = json.loads((path / MANIFEST).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise RunDirError(f"{path / MANIFEST}: unreadable ({exc})") from exc
    if not isinstance(data, dict) or data.get("format") != MANIFEST_FORMAT:
        raise RunDirError(f"{path / MANIFEST}: not a {MANIFEST_FORMAT} manifest")
    return data


def _describe(config: dict[str, Any]) -> str:
    keys = ("rig", "tasks", "methods", "ablations", "trials", "seed")
    return ", ".join(f"{k}={config.get(k)}" for k in keys if k in config)
