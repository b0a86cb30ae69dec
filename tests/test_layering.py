"""The package layering, as a user meets it: running a policy loads no training code, ``pbhw
--help`` loads none of the heavy libraries, and every error the project raises has the project's
root (``make lint`` checks the import contracts themselves)."""

from __future__ import annotations

import ast
import builtins
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ("pbhw", "sim", "drivers", "calibration")


def _fresh(code: str) -> dict[str, object]:
    """Run ``code`` in a fresh interpreter; it prints one JSON line, returned."""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_loading_every_shipped_artifact_imports_no_training_code() -> None:
    got = _fresh(
        "import json, sys\n"
        "from pbhw.policy.interface import PAPER_METHODS, load_policy\n"
        "from pbhw.tasks import TASKS\n"
        "loaded = [(m, t, load_policy(m, t).name) for m in PAPER_METHODS for t in TASKS]\n"
        "print(json.dumps({'loaded': loaded,\n"
        "    'training': sorted(m for m in sys.modules if m.startswith(('pbhw.learning', 'pbhw.cli')))}))\n"
    )
    assert len(got["loaded"]) == 15, got["loaded"]  # 5 methods x 3 tasks
    assert got["training"] == []


@pytest.mark.parametrize("argv", [["--help"], ["eval", "--help"], ["train", "--help"], ["calibrate", "--help"]])
def test_help_imports_neither_torch_mujoco_nor_pinocchio(argv: list[str]) -> None:
    got = _fresh(
        "import contextlib, io, json, sys\n"
        "from pbhw.cli.main import main\n"
        "with contextlib.redirect_stdout(io.StringIO()) as out, contextlib.suppress(SystemExit):\n"
        f"    main({argv!r})\n"
        "print(json.dumps({'usage': out.getvalue()[:6],\n"
        "    'heavy': sorted(m for m in ('torch', 'mujoco', 'pinocchio') if m in sys.modules)}))\n"
    )
    assert got["usage"] == "usage:"
    assert got["heavy"] == []


def _plain_raises() -> list[str]:
    """``raise ValueError(...)`` / ``raise RuntimeError(...)`` (or bare names) in the source."""
    found = []
    for top in SOURCE:
        for path in sorted((ROOT / top).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Raise) and node.exc is not None:
                    exc = node.exc.func if isinstance(node.exc, ast.Call) else node.exc
                    if isinstance(exc, ast.Name) and exc.id in ("ValueError", "RuntimeError", "Exception"):
                        found.append(f"{path.relative_to(ROOT)}:{node.lineno} {exc.id}")
    return found


def test_no_plain_value_or_runtime_errors_are_raised() -> None:
    assert _plain_raises() == []


BUILTIN_EXCEPTIONS = {n for n, v in vars(builtins).items() if isinstance(v, type) and issubclass(v, BaseException)}


def test_no_exception_class_outside_the_root() -> None:
    """Every exception class the project defines has a base other than Python's own (all of
    which derive from ``PbhwError``, checked below for pbhw.errors)."""
    found = []
    for top in SOURCE:
        for path in sorted((ROOT / top).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.ClassDef) and node.bases and path.name != "errors.py":
                    names = {b.id for b in node.bases if isinstance(b, ast.Name)}
                    if names and names <= BUILTIN_EXCEPTIONS and len(names) == len(node.bases):
                        found.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name}")
    assert found == []


def test_every_project_error_derives_from_the_root() -> None:
    import pbhw.errors as errors

    classes = [c for c in vars(errors).values() if isinstance(c, type) and issubclass(c, BaseException)]
    assert len(classes) > 10
    assert all(issubclass(c, errors.PbhwError) for c in classes if c.__module__ == errors.__name__)
    assert issubclass(errors.InvalidArgumentError, ValueError) and issubclass(errors.ConfigError, ValueError)
