"""Where an artifact or a run came from: the command line that made it and the source tree's
git commit. Trained policies, skill sets and evaluation manifests all record these two.

The command is what a user would type to make the artifact again. When the ``pbhw`` CLI made it
(:func:`pbhw.cli.main.main` records its arguments with :func:`record_cli_invocation`), that is
``pbhw <arguments>`` however the entry point was reached: the ``pbhw`` script, ``python -c``
calling :func:`pbhw.cli.main.main`, or a test calling it directly. Otherwise it is the process's own
command line.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import shlex
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

_cli_args: list[str] | None = None


def record_cli_invocation(args: Sequence[str]) -> None:
    """Note that the ``pbhw`` CLI runs with ``args`` (its arguments after ``pbhw``)."""
    global _cli_args
    _cli_args = [str(a) for a in args]


def invocation() -> str:
    """The command line that is making this artifact (see the module docstring)."""
    if _cli_args is not None:
        return shlex.join(["pbhw", *_cli_args])
    return shlex.join(sys.argv)


def git_commit() -> str:
    """The source tree's commit (with ``+dirty`` when tracked files have changes), or
    ``unknown`` outside a git checkout."""
    root = Path(__file__).resolve().parent.parent
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True, timeout=10
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=root, capture_output=True, text=True, check=True, timeout=10,
        ).stdout.strip()  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return sha + ("+dirty" if dirty else "")


_SOURCE_PACKAGES = ("pbhw", "pbhw.sim", "pbhw.drivers", "pbhw.calibration")
_SOURCE_SUFFIXES = (".py", ".toml", ".xml")


@functools.cache
def source_digest() -> str:
    """SHA-256 prefix of the installed pbhw source (its ``.py``, ``.toml`` and ``.xml`` files,
    by package-relative path and contents): the code version an evaluation run fingerprints.

    Unlike the git commit it covers uncommitted edits, and it exists in an installed wheel. Policy
    artifacts are not part of it (runs digest the ones they use).
    """
    h = hashlib.sha256()
    for name in _SOURCE_PACKAGES:
        spec = importlib.util.find_spec(name)
        if spec is None or not spec.submodule_search_locations:
            continue
        for root in spec.submodule_search_locations:
            base = Path(root)
            for path in sorted(p for p in base.rglob("*") if p.suffix in _SOURCE_SUFFIXES and p.is_file()):
                rel = path.relative_to(base)
                if "__pycache__" in rel.parts or (name == "pbhw" and rel.parts[0] in ("sim", "drivers", "calibration")):
                    continue
                h.update(f"{name}/{rel.as_posix()}\0".encode())
                h.update(path.read_bytes())
                h.update(b"\0")
    return h.hexdigest()[:16]
