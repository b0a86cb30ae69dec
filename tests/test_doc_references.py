"""Every dotted ``pbhw.…`` name in the README, docs/ and the docstrings names something that
exists: after a module is split or a name moves, a stale reference fails here, not in a reader."""

from __future__ import annotations

import importlib
import inspect
import re
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = re.compile(r"(?<![\"'])\bpbhw(?:\.[A-Za-z_][A-Za-z0-9_]*)++(?![/-])")
"""A dotted name, not in a string literal nor followed by ``/`` or ``-`` (format tags such as
``"pbhw.skillset/1"`` are not names)."""


def _documents() -> list[Path]:
    docs = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    return docs + [p for top in ("pbhw", "sim", "drivers", "calibration") for p in sorted((ROOT / top).rglob("*.py"))]


def _resolves(reference: str) -> bool:
    """Whether ``reference`` is a module, or a module's attribute chain; an instance attribute
    counts where its class assigns ``self.<name>``."""
    parts = reference.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj: object = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        for attr in parts[i:]:
            if hasattr(obj, attr):
                obj = getattr(obj, attr)
            elif isinstance(obj, type) and not isinstance(obj, ModuleType):
                return f"self.{attr}" in inspect.getsource(obj)
            else:
                return False
        return True
    return False


def test_every_dotted_pbhw_name_in_the_docs_and_docstrings_exists() -> None:
    stale = sorted(
        f"{path.relative_to(ROOT)}: {ref}"
        for path in _documents()
        for ref in {m.group(0).rstrip(".") for m in REFERENCE.finditer(path.read_text())}
        if not ref.endswith((".py", ".json", ".toml", ".pt", ".md")) and not _resolves(ref)
    )
    assert stale == []
