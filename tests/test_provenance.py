"""Provenance of trained artifacts: the command recorded is the ``pbhw`` command line however
pbhw.cli.main.main was reached (the script, ``python -c``, a test), and the commit is the checkout's."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from pbhw import provenance
from pbhw.cli.main import main
from pbhw.policy.skill_set import shipped_skills_dir

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def no_recorded_cli(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(provenance, "_cli_args", None)


def test_artifact_records_the_pbhw_command_and_the_commit(tmp_path: Path) -> None:
    (tmp_path / "skills").mkdir()
    for f in shipped_skills_dir().glob("open_cap.*"):
        shutil.copy(f, tmp_path / "skills" / f.name)
    args = ["train", "baseline1", "--task", "open_cap", "--policies", str(tmp_path)]
    assert main(args) == 0  # sys.argv here is pytest's
    prov = json.loads((tmp_path / "baseline1" / "open_cap.json").read_text())
    assert prov["command"] == f"pbhw train baseline1 --task open_cap --policies {tmp_path}"
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    if head:  # a git checkout (CI's clone is one)
        assert prov["commit"].removesuffix("+dirty") == head


def test_outside_the_cli_the_process_command_line_is_recorded(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("sys.argv", ["/opt/lab/train_all.py", "--mask", "b^f,f_c", "two words"])
    assert provenance.invocation() == "/opt/lab/train_all.py --mask 'b^f,f_c' 'two words'"
    provenance.record_cli_invocation(["eval", "--task", "open_cap"])
    assert provenance.invocation() == "pbhw eval --task open_cap"
