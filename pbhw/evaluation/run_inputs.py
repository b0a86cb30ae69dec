"""A run's inputs beyond its options, and their digests in the manifest: the resolved rig config,
the calibration files, the policy artifacts, the source code. A resume is refused when any of them
changed since the run started (its finished trials belong to the old inputs), and a run whose
policies do not load is refused before any trial runs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any

from pbhw.errors import ConfigError
from pbhw.evaluation.manifest import EvalConfig, InjectedFault, RunDir
from pbhw.policy.interface import PAPER_METHODS, artifact_paths, default_policies_dir, load_policy
from pbhw.provenance import source_digest


def _digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()[:16]


def rig_digest(rig_json: dict[str, Any]) -> str:
    """SHA-256 prefix of a resolved rig config (:func:`resolved_rig_config`), as the manifest
    records it."""
    return _digest(json.dumps(rig_json, sort_keys=True).encode())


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
        rig_digest=rig_digest(resolved_rig_config(config.rig, ())),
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
