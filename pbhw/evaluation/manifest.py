"""The evaluation run directory: its configuration, its manifest, and resuming it.

A run directory holds::

    manifest.json                 format, config (what defines the run), fingerprint, commit,
                                  the planned trials (key -> log path), status
    trials/<task>/<method>/<ablation>/trial_000.h5   one durable log per finished trial
    results.json, report.md, plots/*.png             written when the run completes

    set_aside/...                                 trial logs found unreadable or inconsistent

A trial counts as done when its final ``.h5`` exists, matches the SHA-256 digest the manifest
recorded when the trial finished, reads back (every dataset carries HDF5's Fletcher-32
checksum) and belongs to this run (its ``run_fingerprint`` attribute). A log that fails any of
these is moved to ``set_aside/`` (never deleted), reported, and redone; a leftover
``.h5.partial`` is the interrupted trial, deleted and redone.

The fingerprint is a hash of everything that determines the results: the options, the rig
config's *contents* (as resolved and validated, not its path), the calibration files' contents,
every policy artifact's digest and the source code's digest. A new run in a folder that holds
another is refused; resuming a run whose inputs changed since it started is refused, naming
what differs, rather than mixing trials of two configurations.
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
from pbhw.evaluation.protocol import ProtocolConfig, TrialSpec, trial_key
from pbhw.evaluation.trial_log import PARTIAL_SUFFIX, TrialLogError, file_digest, read_trial
from pbhw.provenance import git_commit
from pbhw.rig_config import FaultConfig

MANIFEST = "manifest.json"
MANIFEST_FORMAT = "pbhw-eval-run"
MANIFEST_VERSION = 2
SET_ASIDE = "set_aside"
MAX_TRIALS = 10_000
"""Trials per group at most (a run plans every trial up front)."""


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
        rig_digest: SHA-256 prefix of the resolved, validated rig config (its contents).
        calibration_digests: ``(file name, sha256 prefix)`` of each file in ``calibration_dir``.
        code_digest: SHA-256 prefix of the pbhw source files (:func:`pbhw.provenance.source_digest`).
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
    rig_digest: str = ""
    calibration_digests: tuple[tuple[str, str], ...] = ()
    code_digest: str = ""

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
                rig_digest=str(data["rig_digest"]),
                calibration_digests=tuple((str(k), str(v)) for k, v in data["calibration_digests"]),
                code_digest=str(data["code_digest"]),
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
        fingerprint = self.fingerprint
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
                        run_fingerprint=fingerprint,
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


REQUIRED_TRIAL_ATTRS: dict[str, type | tuple[type, ...]] = {
    "task": str,
    "method": str,
    "ablation": str,
    "trial": int,
    "run_fingerprint": str,
    "success": (bool, int),
    "cause": str,
    "duration_s": (float, int),
    "max_accel_m_s2": list,
}
"""Attributes every finished trial log has, and their types (what the report reads)."""


@dataclass(frozen=True)
class SetAside:
    """A trial log moved out of the way on resume: where it went and why."""

    key: str
    moved_to: Path
    reason: str


@dataclass
class RunDir:
    """A run directory and its manifest.

    Attributes:
        digests: ``trial key -> SHA-256`` of each finished trial's log, as recorded when it
            finished; verified on resume and before every report.
        set_aside: The logs moved aside (by :meth:`completed`, now or when the run was resumed
            before).
    """

    path: Path
    config: EvalConfig
    commit: str
    digests: dict[str, str] = field(default_factory=dict)
    set_aside: list[SetAside] = field(default_factory=list)
    rig_config: dict[str, Any] = field(default_factory=dict)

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
                "rig_config": self.rig_config,
                "trials": {s.key: str(Path(s.log_path).relative_to(self.path)) for s in specs},
                "digests": self.digests,
                "set_aside": [
                    {"key": a.key, "moved_to": str(a.moved_to.relative_to(self.path)), "reason": a.reason}
                    for a in self.set_aside
                ],
            },
        )

    @classmethod
    def create(cls, path: Path, config: EvalConfig, rig_config: dict[str, Any] | None = None) -> RunDir:
        """A new run in ``path``; refuses a directory that already holds a run."""
        if path.exists() and not path.is_dir():
            raise RunDirError(f"{path} exists and is not a directory; choose another --out")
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
        run = cls(path, config, git_commit(), rig_config=dict(rig_config or {}))
        run.write_manifest("running")
        return run

    @classmethod
    def open(cls, path: Path) -> RunDir:
        """An existing run, to resume."""
        if not path.is_dir():
            raise RunDirError(f"{path} is not a directory holding a pbhw run")
        if not (path / MANIFEST).exists():
            raise RunDirError(f"{path} holds no pbhw run ({MANIFEST} not found)")
        data = read_manifest(path)
        if data.get("format_version") != MANIFEST_VERSION:
            raise RunDirError(
                f"{path / MANIFEST}: format version {data.get('format_version')!r}, this pbhw reads "
                f"{MANIFEST_VERSION} (the run was made by another pbhw version); start a new run"
            )
        config = EvalConfig.from_json(data.get("config", {}))
        if data.get("fingerprint") != config.fingerprint:
            raise RunDirError(f"{path / MANIFEST}: fingerprint does not match its config (edited by hand?)")
        digests = data.get("digests", {})
        if not isinstance(digests, dict):
            raise RunDirError(f"{path / MANIFEST}: 'digests' must be a table of trial key -> SHA-256")
        rig_config = data.get("rig_config", {})
        try:
            set_aside = [
                SetAside(str(a["key"]), path / a["moved_to"], str(a["reason"])) for a in data.get("set_aside", [])
            ]
        except (KeyError, TypeError) as exc:
            raise RunDirError(f"{path / MANIFEST}: malformed 'set_aside' list ({exc})") from exc
        return cls(
            path, config, str(data.get("commit", "unknown")), {str(k): str(v) for k, v in digests.items()},
            set_aside, rig_config=rig_config if isinstance(rig_config, dict) else {},
        )  # fmt: skip

    def record(self, key: str, log_path: str | Path) -> None:
        """Note a finished trial's log digest in the manifest (durably)."""
        self.digests[key] = file_digest(log_path)
        self.write_manifest("running")

    def check_log(self, spec: TrialSpec) -> str:
        """Why the finished log of ``spec`` cannot be kept ('' when it can): digest, readability
        (HDF5 checksums included), required attributes, and that it is this trial of this run."""
        log = Path(spec.log_path)
        expected = self.digests.get(spec.key)
        if expected is not None and file_digest(log) != expected:
            return "its SHA-256 differs from the one recorded when the trial finished (changed or corrupted since)"
        try:
            attrs = read_trial(log)["attrs"]
        except TrialLogError as exc:
            return f"unreadable: {exc}"
        for name, kind in REQUIRED_TRIAL_ATTRS.items():
            if name not in attrs:
                return f"attribute {name!r} is missing"
            if not isinstance(attrs[name], kind):
                return f"attribute {name!r} is {type(attrs[name]).__name__} {attrs[name]!r}"
        if attrs["run_fingerprint"] != self.config.fingerprint:
            return f"it belongs to another run (fingerprint {attrs['run_fingerprint']})"
        found = trial_key(attrs["task"], attrs["method"], attrs["ablation"], int(attrs["trial"]))
        if found != spec.key:
            return f"it holds trial {found}"
        return ""

    def completed(self) -> set[str]:
        """Keys of the trials whose final logs pass :meth:`check_log`. Leftovers of an
        interrupted trial (``.h5.partial``) are deleted; every other log that fails the check
        is moved to ``set_aside/`` (listed in :attr:`set_aside` and the manifest) and redone.
        A valid log the manifest has no digest for (the run was killed between the trial's
        rename and the manifest update) is kept and its digest recorded."""
        done: set[str] = set()
        for partial in self.path.glob(f"trials/**/*{PARTIAL_SUFFIX}"):
            partial.unlink()
        changed = False
        for spec in self.config.specs(self.path):
            log = Path(spec.log_path)
            if not log.exists():
                if self.digests.pop(spec.key, None) is not None:
                    changed = True
                continue
            reason = self.check_log(spec)
            if reason:
                self._move_aside(spec, reason)
                self.digests.pop(spec.key, None)
                changed = True
                continue
            if spec.key not in self.digests:
                self.digests[spec.key] = file_digest(log)
                changed = True
            done.add(spec.key)
        if changed:
            self.write_manifest("running")
        return done

    def _move_aside(self, spec: TrialSpec, reason: str) -> None:
        log = Path(spec.log_path)
        target = self.path / SET_ASIDE / log.relative_to(self.path)
        n = 1
        while target.exists():
            target = target.with_name(f"{log.stem}.{n}{log.suffix}")
            n += 1
        target.parent.mkdir(parents=True, exist_ok=True)
        log.replace(target)
        self.set_aside.append(SetAside(spec.key, target, reason))

    def verify(self) -> None:
        """Before a report: every planned trial's log exists and matches its recorded digest.

        Raises:
            RunDirError: naming the trials that do not, and how to redo them.
        """
        bad = []
        for spec in self.config.specs(self.path):
            expected = self.digests.get(spec.key)
            log = Path(spec.log_path)
            if expected is None or not log.exists():
                bad.append(f"{spec.key} (no recorded log)")
            elif file_digest(log) != expected:
                bad.append(f"{spec.key} (log changed since it was recorded)")
        if bad:
            shown = ", ".join(bad[:5]) + (f" and {len(bad) - 5} more" if len(bad) > 5 else "")
            raise RunDirError(
                f"{self.path}: {shown}; `pbhw eval --resume {self.path}` sets such logs aside and redoes them"
            )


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
