"""Trial logs are complete or absent: written under a temporary name, renamed when done."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from pbhw.evaluation.trial_log import TrialLogError, TrialLogWriter, read_trial


def test_round_trip(tmp_path: Path) -> None:
    """Streams, events and attributes come back as written; standard h5py opens the file."""
    log = TrialLogWriter(tmp_path / "t" / "trial_000.h5", {"task": "open_cap", "trial": 0, "config": {"a": 1}})
    for i in range(5):
        log.append("robot", time_s=i * 1e-3, q_rad=np.full(7, i, dtype=float))
    log.event(0.002, "safety", "rate_limit")
    path = log.close(success=True, duration_s=0.005)
    data = read_trial(path)
    assert data["attrs"]["task"] == "open_cap" and data["attrs"]["success"] is True
    assert data["attrs"]["config"] == {"a": 1}
    np.testing.assert_array_equal(data["robot"]["q_rad"][:, 0], np.arange(5.0))
    assert data["events"] == [(0.002, "safety", "rate_limit")]
    with h5py.File(path, "r") as f:
        assert f["robot/q_rad"].shape == (5, 7)
    assert not (tmp_path / "t" / "trial_000.h5.partial").exists()


def test_inconsistent_fields_are_refused(tmp_path: Path) -> None:
    log = TrialLogWriter(tmp_path / "trial_000.h5", {})
    log.append("robot", time_s=0.0, q_rad=np.zeros(7))
    with pytest.raises(ValueError, match="has fields"):
        log.append("robot", time_s=0.0)


def test_an_exception_leaves_no_final_file(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError), TrialLogWriter(tmp_path / "trial_001.h5", {}) as log:
        log.append("robot", time_s=0.0)
        raise RuntimeError("the trial crashed")
    assert list(tmp_path.iterdir()) == []


def test_a_killed_writer_leaves_no_final_file(tmp_path: Path) -> None:
    """SIGKILL while the trial runs: no file with the final name appears."""
    code = (
        "import os, signal, numpy as np\n"
        "from pbhw.evaluation.trial_log import TrialLogWriter\n"
        f"log = TrialLogWriter({str(tmp_path / 'trial_002.h5')!r}, {{}})\n"
        "log.append('robot', q=np.zeros(7))\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    subprocess.run([sys.executable, "-c", code], check=False)
    assert not (tmp_path / "trial_002.h5").exists()


def test_not_a_trial_log(tmp_path: Path) -> None:
    bad = tmp_path / "x.h5"
    bad.write_bytes(b"not hdf5")
    with pytest.raises(TrialLogError, match="not a readable HDF5"):
        read_trial(bad)
