"""The evaluation runner: determinism across workers, kill-and-resume, injected faults, bad
input. Trials are short (1 s policy time limit) and few; the scripted reference drives them."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pbhw.cli.main import main
from pbhw.errors import ConfigError
from pbhw.evaluation.manifest import RunDir, RunDirError
from pbhw.evaluation.protocol import ProtocolConfig, start_position
from pbhw.evaluation.runner import EvalSummary, make_config, parse_fault, run_evaluation
from pbhw.evaluation.trial_log import read_trial
from pbhw.policy.interface import (
    PolicyArtifactError,
    PolicyError,
    PolicyUnavailableError,
    default_policies_dir,
    load_policy,
)
from pbhw.sim.scene import TASK_OBJECTS
from pbhw.tasks import SUCCESS_THRESHOLD

FAST = ProtocolConfig(time_limit_s=1.0, success_hold_s=0.2)
FAST_ARGS = ["--method", "scripted", "--trials", "2", "--seed", "3", "--time-limit", "1.0", "--success-hold", "0.2"]


def _config(**kw: object) -> object:
    base: dict[str, object] = {"methods": ["scripted"], "trials": 2, "seed": 3, "protocol": FAST}
    base.update(kw)
    return make_config(**base)  # type: ignore[arg-type]


def _results(run_dir: Path) -> dict[str, object]:
    data = json.loads((run_dir / "results.json").read_text())
    assert isinstance(data, dict)
    return data


def _same_run(a: Path, b: Path) -> None:
    """results.json of two runs agree (the commit only differs if HEAD moved in between)."""
    ra, rb = _results(a), _results(b)
    assert ra["commit"] and rb["commit"]
    ra.pop("commit")
    rb.pop("commit")
    assert ra == rb


@pytest.fixture(scope="module")
def run_one_worker(tmp_path_factory: pytest.TempPathFactory) -> EvalSummary:
    out = tmp_path_factory.mktemp("eval") / "w1"
    assert main(["eval", *FAST_ARGS, "--workers", "1", "--out", str(out), "--quiet"]) == 0
    return EvalSummary(out, _results(out)["rows"], {}, 2, 0.0)  # type: ignore[arg-type]


def test_run_writes_results_report_plots_and_logs(run_one_worker: EvalSummary) -> None:
    out = run_one_worker.run_dir
    data = _results(out)
    (row,) = data["rows"]  # type: ignore[misc]
    for key in ("task", "method", "ablation", "trials", "successes", "success_rate", "wilson95",
                "max_accel_mean", "max_accel_std", "duration_mean_s", "duration_std_s", "success_duration_mean_s",
                "success_duration_std_s", "seed"):  # fmt: skip
        assert key in row
    assert row["trials"] == 2 and row["seed"] == 3 and row["method"] == "scripted"
    assert data["commit"] and data["config"]["trials"] == 2  # type: ignore[index]
    report = (out / "report.md").read_text()
    assert "Table II" in report and "scripted expert reference" in report
    assert {p.name for p in (out / "plots").iterdir()} >= {"success_bars.png"}
    log = read_trial(out / "trials/open_cap/scripted/all/trial_000.h5")
    for stream, field in (("robot", "q_rad"), ("command", "tau_sent_Nm"), ("command", "tau_requested_Nm"),
                          ("command", "interventions"), ("policy", "s_t"), ("policy", "ratios"),
                          ("reward", "cap_angle_rad")):  # fmt: skip
        assert len(log[stream][field]) > 0, (stream, field)
    assert len(log["robot"]["time_s"]) == len(log["command"]["time_s"])
    assert any(kind == "phase:policy" for _, kind, _ in log["events"])
    assert json.loads((out / "manifest.json").read_text())["status"] == "complete"


def test_two_workers_give_the_same_results(run_one_worker: EvalSummary, tmp_path: Path) -> None:
    summary = run_evaluation(_config(), tmp_path / "w2", workers=2, quiet=True, plots=False)  # type: ignore[arg-type]
    _same_run(summary.run_dir, run_one_worker.run_dir)


def test_a_ray_cluster_gives_the_same_results(run_one_worker: EvalSummary, ray_cluster: str, tmp_path: Path) -> None:
    """``pbhw eval --ray``: the trials on a local Ray cluster, the same results as one worker."""
    assert main(["eval", *FAST_ARGS, "--ray", ray_cluster, "--out", str(tmp_path / "ray"), "--quiet"]) == 0
    _same_run(run_one_worker.run_dir, tmp_path / "ray")


def test_sigkill_then_resume_gives_the_same_results(run_one_worker: EvalSummary, tmp_path: Path) -> None:
    out = tmp_path / "killed"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    cmd = [sys.executable, "-m", "pbhw.cli.main", "eval", *FAST_ARGS, "--quiet"]
    proc = subprocess.Popen([*cmd, "--workers", "1", "--out", str(out)], env=env)
    first = out / "trials/open_cap/scripted/all/trial_000.h5"
    deadline = time.monotonic() + 60
    while not first.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)  # into trial 1
    assert proc.poll() is None, "the run finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (out / "results.json").exists()
    # Simulate the crash mid-write of the interrupted trial too.
    (first.parent / "trial_001.h5.partial").write_bytes(b"half a file")
    subprocess.run([*cmd[:3], "eval", "--resume", str(out), "--quiet"], env=env, check=True)
    assert not list(out.glob("trials/**/*.partial"))
    _same_run(out, run_one_worker.run_dir)
    assert sorted(p.name for p in first.parent.iterdir()) == ["trial_000.h5", "trial_001.h5"]


def test_injected_reflex_and_sensor_disconnect_fail_one_trial_each(tmp_path: Path) -> None:
    # Trial 2: reflexes every 50 ms keep faulting the arm while it brakes after the first one,
    # past the recoveries the protocol allows: that trial fails, and the run still completes.
    burst = tuple(parse_fault(f"2:arm:reflex:{2.0 + 0.05 * k:.2f}") for k in range(6))
    faults = (parse_fault("0:arm:reflex:2.0"), parse_fault("1:board:disconnect:1.5"), *burst)
    summary = run_evaluation(_config(faults=faults, trials=3), tmp_path / "faults", workers=1, quiet=True, plots=False)  # type: ignore[arg-type]
    (row,) = summary.rows
    assert row["trials"] == 3 and row["successes"] == 0
    assert row["failures"] == {"reflex": 2, "sensor_fault": 1}
    logs = [read_trial(tmp_path / f"faults/trials/open_cap/scripted/all/trial_00{i}.h5") for i in range(3)]
    assert logs[0]["attrs"]["cause"] == "reflex" and "injected reflex" in logs[0]["attrs"]["cause_detail"]
    assert logs[1]["attrs"]["cause"] == "sensor_fault"
    kinds = [[k for _, k, _ in log["events"]] for log in logs]
    assert "fail:reflex" in kinds[0] and "arm:recovered" in kinds[0] and "phase:retract" in kinds[0]
    assert "fail:sensor_fault" in kinds[1] and "phase:retract" in kinds[1]
    assert logs[0]["attrs"]["arm_recovered"] and logs[1]["attrs"]["arm_recovered"]
    assert not logs[2]["attrs"]["arm_recovered"] and "could not be recovered" in logs[2]["attrs"]["cause_detail"]
    assert "arm:unrecovered" in kinds[2] and "phase:retract" not in kinds[2]
    assert (tmp_path / "faults/results.json").exists()


def test_bad_input_errors(run_one_worker: EvalSummary, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ConfigError, match="unknown task"):
        make_config(tasks=["open_door"], methods=["scripted"])
    with pytest.raises(PolicyError, match="unknown method"):
        make_config(methods=["magic"])
    with pytest.raises(ConfigError, match="trials"):
        make_config(methods=["scripted"], trials=0)
    assert main(["eval", "--method", "scripted", "--trials", "0", "--out", str(tmp_path / "x")]) == 2
    assert "trials" in capsys.readouterr().err
    with pytest.raises(RunDirError, match="different run"):
        run_evaluation(_config(seed=4), run_one_worker.run_dir, quiet=True)  # type: ignore[arg-type]
    with pytest.raises(RunDirError, match="already holds this run"):
        run_evaluation(_config(), run_one_worker.run_dir, quiet=True)  # type: ignore[arg-type]
    # A paper method without its trained artifact: the file and the command that creates it.
    empty = tmp_path / "no_policies"
    empty.mkdir()
    with pytest.raises(PolicyUnavailableError, match=r"blend-state/open_cap\.pt.*pbhw train --method blend-state"):
        run_evaluation(
            make_config(methods=["blend-state"], trials=1, policies_dir=str(empty)), tmp_path / "y", quiet=True
        )
    assert not (tmp_path / "y").exists()
    # An artifact trained for another task.
    art = tmp_path / "policies" / "blend-state"
    art.mkdir(parents=True)
    (art / "open_cap.pt").write_bytes(b"weights")
    (art / "open_cap.json").write_text(
        json.dumps({"format": "pbhw-policy", "method": "blend-state", "task": "turn_dial"})
    )
    with pytest.raises(PolicyArtifactError, match="trained for task 'turn_dial', not 'open_cap'"):
        load_policy("blend-state", "open_cap", tmp_path / "policies")


def test_protocol_pieces() -> None:
    # Success thresholds agree with the scene's; starts depend on (seed, index) only, in the cube.
    assert SUCCESS_THRESHOLD["open_cap"] == pytest.approx(TASK_OBJECTS["open_cap"].success_angle_rad, abs=1e-4)
    assert SUCCESS_THRESHOLD["turn_dial"] == pytest.approx(TASK_OBJECTS["turn_dial"].success_angle_rad, abs=1e-4)
    c = np.array([0.5, 0.0, 0.35])
    a, b = start_position(c, 0.2, 7, 3), start_position(c, 0.2, 7, 3)
    assert np.array_equal(a, b) and not np.array_equal(a, start_position(c, 0.2, 7, 4))
    assert np.all(np.abs(a - c) <= 0.1)
    with pytest.raises(ConfigError):
        parse_fault("x:arm:reflex")


def test_retrained_policies_are_a_new_run_and_resuming_across_them_is_refused(tmp_path: Path) -> None:
    policies = tmp_path / "policies"
    (policies / "baseline1").mkdir(parents=True)
    for suffix in (".pt", ".json"):
        shutil.copy(default_policies_dir() / "baseline1" / f"open_cap{suffix}", policies / "baseline1")
    config = make_config(methods=["baseline1"], trials=1, policies_dir=str(policies))
    assert [k for k, _ in config.policy_digests] == ["baseline1/open_cap"]
    RunDir.create(tmp_path / "run", config)
    artifact = policies / "baseline1" / "open_cap.pt"
    artifact.write_bytes(artifact.read_bytes() + b"\0")  # "retrained"
    retrained = make_config(methods=["baseline1"], trials=1, policies_dir=str(policies))
    assert retrained.fingerprint != config.fingerprint
    with pytest.raises(ConfigError, match=r"since the run started: the policy artifacts \(baseline1/open_cap\)"):
        run_evaluation(resume=tmp_path / "run", quiet=True)


def test_default_output_folder_is_the_run_and_running_again_reports_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    args = ["eval", "--method", "scripted", "--trials", "1", "--time-limit", "0.5", "--workers", "1"]
    assert main(args) == 0
    (run,) = (tmp_path / "out" / "eval").iterdir()
    log = run / "trials/open_cap/scripted/all/trial_000.h5"
    mtime = log.stat().st_mtime_ns
    capsys.readouterr()
    assert main(args) == 0  # the same run: reported again, nothing rerun
    assert "1/1 trials kept, 0 to run" in capsys.readouterr().out
    assert log.stat().st_mtime_ns == mtime and (run / "results.json").exists()
