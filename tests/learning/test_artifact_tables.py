"""The artifact tables in docs/experiments.md: made from the provenance JSON, and current."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pbhw.errors import ConfigError
from pbhw.learning.artifact_tables import BEGIN, END, artifact_tables, main, replace_section

DOC = Path(__file__).resolve().parents[2] / "docs" / "experiments.md"


def test_the_documented_tables_are_those_of_the_shipped_artifacts() -> None:
    assert main(["--check", str(DOC)]) == 0


def _write(path: Path, doc: dict[str, object]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc))


def test_rows_carry_the_provenance_figures(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _write(tmp_path / "blend-time" / "open_cap.json", {
        "method": "blend-time", "task": "open_cap", "commit": "0123456789abcdef+dirty",
        "training": {"episodes": 7, "training_wall_s": 120.0, "per_batch_success": [0.5, 0.75]},
    })  # fmt: skip
    _write(tmp_path / "blend-time" / "turn_dial.json", {
        "method": "blend-time", "task": "turn_dial", "commit": "fedcba9876543210", "transferred_from": "open_cap",
        "trained_episodes": 24, "wall_s": 30.0, "final_skill_refined_in_chain": {"kept_iteration": 2},
    })  # fmt: skip
    tables = artifact_tables(tmp_path)
    assert "| blend-time | open_cap | REPS on θ | 7 | 2.0 | 0.75 | 01234567 (dirty) |" in tables
    assert "(kept iteration 2) | 24 | 0.5 |  | fedcba98 |" in tables
    assert "turn_breaker" not in tables
    doc = tmp_path / "doc.md"
    doc.write_text(f"# x\n{BEGIN}\nold\n{END}\ntail\n")
    assert main(["--policies", str(tmp_path), "--check", str(doc)]) == 1
    assert "stale" in capsys.readouterr().out
    assert main(["--policies", str(tmp_path), "--write", str(doc)]) == 0
    assert doc.read_text() == f"# x\n{BEGIN}\n{tables}{END}\ntail\n"
    assert main(["--policies", str(tmp_path), "--check", str(doc)]) == 0
    with pytest.raises(ConfigError, match=r"artifact_tables\.markers"):
        replace_section("no markers here", tables)
