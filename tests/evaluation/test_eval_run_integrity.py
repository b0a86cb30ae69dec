"""An evaluation run's integrity against a hostile user: edited inputs between a killed run and
its resume, damaged or edited trial logs, protocol values and faults out of range, errors from
worker processes, SIGTERM, and what the run folder looks like after a failure. Trials are
short (1 s policy time limit); the scripted reference drives them."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import stat
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import h5py
import numpy as np
import pytest

import pbhw.evaluation.run_inputs
import pbhw.evaluation.trial_dispatch
from pbhw.cli.main import main
from pbhw.durable_file import write_text_durably
from pbhw.errors import ConfigError, StaleDataError
from pbhw.evaluation.manifest import SET_ASIDE, RunDir, RunDirError
from pbhw.evaluation.protocol import ProtocolConfig
from pbhw.evaluation.run_inputs import resolved_rig_config
from pbhw.evaluation.runner import make_config, parse_fault, run_evaluation
from pbhw.evaluation.trial_log import TrialLogError, read_trial
from pbhw.rig_config import default_config_path

FAST = ProtocolConfig(time_limit_s=1.0, success_hold_s=0.2)
FAST_ARGS = ["--method", "scripted", "--trials", "2", "--seed", "3", "--time-limit", "1.0", "--success-hold", "0.2"]
LOG0 = "trials/open_cap/scripted/all/trial_000.h5"
LOG1 = "trials/open_cap/scripted/all/trial_001.h5"


@pytest.fixture(scope="module")
def finished(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("integrity") / "run"
    assert main(["eval", *FAST_ARGS, "--workers", "1", "--out", str(out), "--quiet"]) == 0
    return out


def _rows(run_dir: Path) -> list[dict[str, object]]:
    rows = json.loads((run_dir / "results.json").read_text())["rows"]
    assert isinstance(rows, list)
    return rows


def _new_run(path: Path, **kw: object) -> RunDir:
    """A run folder with its manifest and no trial yet (what a run killed at once leaves)."""
    base: dict[str, object] = {"methods": ["scripted"], "trials": 1, "protocol": FAST}
    base.update(kw)
    config = make_config(**base)  # type: ignore[arg-type]
    return RunDir.create(path, config, rig_config=resolved_rig_config(config.rig, ()))


# -- 1: what determines the results is fingerprinted --------------------------------------------


def test_resume_refuses_an_edited_rig_config_and_names_the_key(tmp_path: Path) -> None:
    rig = tmp_path / "my_rig.toml"
    shutil.copy(default_config_path("sim"), rig)
    run = _new_run(tmp_path / "run", rig=str(rig))
    before = run.config.fingerprint
    rig.write_text(rig.read_text().replace("start_cube_size_m = 0.20", "start_cube_size_m = 0.25"))
    after = make_config(rig=str(rig), methods=["scripted"], trials=1, protocol=FAST)
    assert after.fingerprint != before  # the default out/eval/<fingerprint> is a new folder
    with pytest.raises(ConfigError, match=r"the rig config .*my_rig\.toml \(start_cube_size_m 0\.2 -> 0\.25\)"):
        run_evaluation(resume=tmp_path / "run", quiet=True)
    # A comment changes nothing that determines the results: same fingerprint.
    rig.write_text(rig.read_text().replace("start_cube_size_m = 0.25", "start_cube_size_m = 0.20") + "# note\n")
    assert make_config(rig=str(rig), methods=["scripted"], trials=1, protocol=FAST).fingerprint == before


def test_resume_refuses_edited_calibration_files_and_changed_code(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    calib = tmp_path / "calib"
    calib.mkdir()
    (calib / "finger_camera.json").write_text('{"fx": 1}')
    _new_run(tmp_path / "run", calibration_dir=str(calib))
    (calib / "finger_camera.json").write_text('{"fx": 2}')
    with pytest.raises(ConfigError, match=r"the calibration files \(finger_camera\.json\)"):
        run_evaluation(resume=tmp_path / "run", quiet=True)
    (calib / "finger_camera.json").write_text('{"fx": 1}')
    monkeypatch.setattr(pbhw.evaluation.run_inputs, "source_digest", lambda: "0" * 16)
    with pytest.raises(ConfigError, match="the pbhw source code"):
        run_evaluation(resume=tmp_path / "run", quiet=True)


def test_a_trial_log_records_its_run_and_resolved_rig_config(finished: Path) -> None:
    attrs = read_trial(finished / LOG0)["attrs"]
    manifest = json.loads((finished / "manifest.json").read_text())
    assert attrs["run_fingerprint"] == manifest["fingerprint"]
    assert attrs["config_json"]["start_cube_size_m"] == pytest.approx(0.2)
    assert attrs["config_json"]["seed"] != 0  # the trial's own seed, not the shipped file's
    assert set(manifest["digests"]) == {"open_cap/scripted/all/0", "open_cap/scripted/all/1"}
    with h5py.File(finished / LOG0) as f:
        assert f["robot/q_rad"].fletcher32 and f["command/tau_sent_Nm"].fletcher32


# -- 2, 3: damaged and edited logs ----------------------------------------------------------------


def _flip_chunk_byte(path: Path, dataset: str) -> None:
    with h5py.File(path) as f:
        offset = f[dataset].id.get_chunk_info(0).byte_offset
    data = bytearray(path.read_bytes())
    data[offset + 20] ^= 0x10
    path.write_bytes(bytes(data))


def test_damaged_and_edited_logs_are_set_aside_reported_and_redone(
    finished: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run_dir = tmp_path / "run"
    shutil.copytree(finished, run_dir)
    _flip_chunk_byte(run_dir / LOG0, "robot/q_rad")  # inside a compressed, checksummed chunk
    with pytest.raises(TrialLogError, match="damaged"):
        read_trial(run_dir / LOG0)
    with h5py.File(run_dir / LOG1, "r+") as f:  # an edited outcome: only the manifest's digest sees it
        f.attrs["duration_s"] = 0.123
    with pytest.raises(RunDirError, match=r"open_cap/scripted/all/1 \(log changed since it was recorded\)"):
        RunDir.open(run_dir).verify()  # what a report does first
    capsys.readouterr()
    assert main(["eval", "--resume", str(run_dir), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "open_cap/scripted/all/0: its SHA-256 differs" in out and "open_cap/scripted/all/1: its SHA-256" in out
    moved = sorted(p.relative_to(run_dir / SET_ASIDE).as_posix() for p in (run_dir / SET_ASIDE).rglob("*.h5"))
    assert moved == [LOG0, LOG1]
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert [a["key"] for a in manifest["set_aside"]] == ["open_cap/scripted/all/0", "open_cap/scripted/all/1"]
    assert _rows(run_dir) == _rows(finished)  # redone: the same trials again


def test_logs_without_a_recorded_digest_are_checked_for_what_the_report_reads(
    finished: Path, tmp_path: Path
) -> None:
    # A log the manifest has no digest for (killed between the trial's rename and the manifest
    # update): kept if it is whole and this run's; a missing attribute, a truncated file or a
    # log of another trial are moved aside, never deleted.
    run_dir = tmp_path / "run"
    shutil.copytree(finished, run_dir)
    manifest = json.loads((run_dir / "manifest.json").read_text())
    manifest["digests"] = {}
    (run_dir / "manifest.json").write_text(json.dumps(manifest))
    with h5py.File(run_dir / LOG1, "r+") as f:
        del f.attrs["trial"]
    run = RunDir.open(run_dir)
    assert run.completed() == {"open_cap/scripted/all/0"}
    (aside,) = run.set_aside
    assert aside.key == "open_cap/scripted/all/1" and aside.reason == "attribute 'trial' is missing"
    assert aside.moved_to.exists() and not (run_dir / LOG1).exists()
    assert set(json.loads((run_dir / "manifest.json").read_text())["digests"]) == {"open_cap/scripted/all/0"}
    # Truncated, and a log of trial 0 where trial 1's belongs.
    log0 = run_dir / LOG0
    shutil.copy(log0, run_dir / LOG1)
    run = RunDir.open(run_dir)
    run.digests.pop("open_cap/scripted/all/0")
    log0.write_bytes(log0.read_bytes()[:4000])
    assert run.completed() == set()
    reasons = {a.key: a.reason for a in run.set_aside}
    assert reasons["open_cap/scripted/all/0"].startswith("unreadable")
    assert reasons["open_cap/scripted/all/1"] == "it holds trial open_cap/scripted/all/0"
    assert len(list((run_dir / SET_ASIDE).rglob("*.h5"))) == 3


# -- 4: protocol values -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("flag", "value", "field"),
    [
        ("--time-limit", "nan", "protocol.time_limit_s"),
        ("--time-limit", "-1", "protocol.time_limit_s"),
        ("--success-hold", "-5", "protocol.success_hold_s"),
        ("--policy-period", "0", "protocol.policy_period_s"),
        ("--policy-period", "nan", "protocol.policy_period_s"),
    ],
)
def test_protocol_values_out_of_range_are_refused_before_the_run(
    flag: str, value: str, field: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["eval", "--method", "scripted", "--trials", "1", flag, value, "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert f"{field}: {value}" in err and "out of range [" in err
    assert not (tmp_path / "x").exists()


# -- 5: faults and errors from workers ------------------------------------------------------------


@pytest.mark.parametrize(
    ("fault", "message"),
    [
        ("0:arm:reflex:-1", r"fault\.start_s: '0:arm:reflex:-1': -1\.0 is out of range"),
        ("0:arm:reflex:nan", r"fault\.start_s: .*nan is out of range"),
        ("0:board:board_reset", "is a fault of the wire-level board"),
        ("0:finger_camera:reflex", "'reflex' does not apply to finger_camera"),
        ("0:finger_camera:late:1.0", r"a late fault needs delay_s > 0"),
        ("0:finger_camera:drop:1.0:1.0:probability=1.5", r"fault\.probability: .*1\.5 is out of range"),
        ("0:finger_camera:drop:1.0:1.0:delay=3", "unknown parameter 'delay'"),
    ],
)
def test_bad_faults_are_refused_in_the_parent_with_workers(
    fault: str, message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["eval", *FAST_ARGS, "--workers", "2", "--fault", fault, "--out", str(tmp_path / "x")]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "BrokenProcessPool" not in err
    assert any(re.search(message, line) for line in err.splitlines()), err
    assert not (tmp_path / "x").exists()


def test_fault_parameters_reach_the_fault() -> None:
    late = parse_fault("1:finger_camera:late:2.0:0.5:delay_s=0.05").fault
    assert (late.kind, late.start_s, late.duration_s, late.delay_s) == ("late", 2.0, 0.5, 0.05)
    assert parse_fault("0:board:drop:1:2:probability=0.25").fault.probability == 0.25
    assert parse_fault("0:board:garbage:1:2:probability=0.01").fault.kind == "garbage"


def _raise(kind: str) -> None:
    if kind == "config":
        raise ConfigError("fault.start_s", "-1 is out of range [0, 1e6]")
    raise StaleDataError("finger_camera", 0.2, 0.1)


def test_errors_raised_in_a_worker_process_arrive_as_themselves() -> None:
    with ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:
        with pytest.raises(ConfigError, match=r"^fault\.start_s: -1 is out of range") as config_error:
            pool.submit(_raise, "config").result()
        with pytest.raises(StaleDataError, match=r"200\.0 ms old") as stale:
            pool.submit(_raise, "stale").result()
    assert config_error.value.field == "fault.start_s"
    assert (stale.value.device, stale.value.age_s, stale.value.limit_s) == ("finger_camera", 0.2, 0.1)


# -- 6: injected faults leave a trace ---------------------------------------------------------------


def test_camera_faults_and_sensing_counters_are_in_the_trial_log(tmp_path: Path) -> None:
    faults = (
        parse_fault("0:fixed_camera:disconnect:1.5:0.5"),
        parse_fault("0:finger_camera:freeze:1.5:0.3"),
        parse_fault("0:finger_camera:late:2.0:0.3:delay_s=0.02"),
    )
    config = make_config(methods=["scripted"], trials=1, seed=3, protocol=FAST, faults=faults)
    run_evaluation(config, tmp_path / "run", workers=1, quiet=True, plots=False)
    log = read_trial(tmp_path / "run" / LOG0)
    attrs = log["attrs"]
    assert [(f["device"], f["kind"]) for f in attrs["faults"]] == [
        ("fixed_camera", "disconnect"), ("finger_camera", "freeze"), ("finger_camera", "late"),
    ]  # fmt: skip
    assert attrs["faults"][2]["delay_s"] == 0.02
    starts = [(t, d) for t, k, d in log["events"] if k == "fault:start"]
    assert (1.5, "fixed_camera:disconnect probability 1.0") in starts
    assert (2.0, "finger_camera:late probability 1.0 delay 0.02 s") in starts
    assert (2.0, "fixed_camera:disconnect probability 1.0") in [(t, d) for t, k, d in log["events"] if k == "fault:end"]
    counters = attrs["device_counters"]
    assert counters["fixed_camera"]["disconnected"] > 0
    assert counters["finger_camera"]["frozen"] > 0 and counters["finger_camera"]["late"] > 0
    assert attrs["sensing_counters"]["frames_finger"] > 0
    times = [t for t, _, _ in log["events"]]
    assert times == sorted(times)


# -- 7: the run folder after failures, signals and file modes ---------------------------------------


def test_no_run_folder_is_left_by_a_rig_that_does_not_load_or_a_run_that_fails_at_once(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(default_config_path("sim").read_text().replace("start_cube_size_m = 0.20", "start_cube_size_m = 7"))
    assert main(["eval", *FAST_ARGS, "--rig", str(bad), "--out", str(tmp_path / "x")]) == 2
    assert "start_cube_size_m: 7.0 is out of range" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()

    def fail(*args: object, **kw: object) -> object:
        raise ConfigError("bench.arm.robot_ip", "no robot answers")

    monkeypatch.setattr(pbhw.evaluation.trial_dispatch, "run_sim_trial", fail)
    assert main(["eval", *FAST_ARGS, "--workers", "1", "--out", str(tmp_path / "y")]) == 2
    assert "no robot answers" in capsys.readouterr().err
    assert not (tmp_path / "y").exists()


def test_out_naming_a_file_and_absurd_trial_counts_are_clear_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    afile = tmp_path / "results.txt"
    afile.write_text("mine")
    assert main(["eval", *FAST_ARGS, "--out", str(afile)]) == 2
    assert "exists and is not a directory" in capsys.readouterr().err
    assert afile.read_text() == "mine"
    assert main(["eval", "--method", "scripted", "--trials", "50000000", "--out", str(tmp_path / "x")]) == 2
    assert "trials: must be in [1, 10000], got 50000000" in capsys.readouterr().err


def test_run_files_get_the_umask_mode_and_folders_are_fsynced(
    finished: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    mask = os.umask(0o022)
    os.umask(mask)
    for name in ("manifest.json", "results.json", "report.md", LOG0):
        assert stat.S_IMODE((finished / name).stat().st_mode) == 0o666 & ~mask, name
    synced: list[bool] = []
    real_fsync = os.fsync

    def fsync(fd: int) -> None:
        synced.append(stat.S_ISDIR(os.fstat(fd).st_mode))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    write_text_durably(tmp_path / "a" / "b.json", "{}")
    assert synced == [False, True]  # the file, then the folder holding the new name


def test_sigterm_stops_like_ctrl_c_and_the_run_resumes(tmp_path: Path) -> None:
    out = tmp_path / "run"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    cmd = [sys.executable, "-m", "pbhw.cli.main", "eval", *FAST_ARGS, "--quiet", "--workers", "1", "--out", str(out)]
    proc = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (out / LOG0).exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "the run finished before it could be stopped"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "SIGTERM: stopping (braking the arm)" in err and "--resume" in err
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "interrupted" and list(manifest["digests"]) == ["open_cap/scripted/all/0"]
    assert not list(out.glob("trials/**/*.partial")) and not (out / LOG1).exists()


def test_events_are_written_in_time_order(tmp_path: Path) -> None:
    from pbhw.evaluation.trial_log import TrialLogWriter

    log = TrialLogWriter(tmp_path / "t.h5", {})
    for t, kind in ((2.0, "late"), (0.5, "early"), (2.0, "late-second"), (1.0, "middle")):
        log.event(t, kind)
    log.append("robot", time_s=np.float64(0.0))
    log.close()
    assert [k for _, k, _ in read_trial(tmp_path / "t.h5")["events"]] == ["early", "middle", "late", "late-second"]


def test_a_partial_calibration_folder_is_filled_for_the_run_not_on_disk(tmp_path: Path) -> None:
    # Only the finger camera calibrated (`pbhw calibrate handeye` alone): the fixed camera's file
    # comes from the sim's ground truth, the log and the report say so, the folder is left as it
    # was, so the run's calibration fingerprint still holds and it resumes.
    from pbhw.calibration.calibration_file import write_calibration
    from pbhw.rig import open_rig
    from pbhw.sim.ground_truth_calibration import calibration_path, ground_truth_calibration_files

    calib = tmp_path / "calib"
    with open_rig("sim") as rig:
        assert rig.world is not None
        finger = ground_truth_calibration_files(rig.world.model, rig.config)["finger_camera"]
    write_calibration(calibration_path(calib, "finger_camera"), finger)
    config = make_config(methods=["scripted"], trials=1, seed=3, protocol=FAST, calibration_dir=str(calib))
    run_evaluation(config, tmp_path / "run", workers=1, quiet=True, plots=False)
    assert sorted(p.name for p in calib.iterdir()) == ["finger_camera.json"]
    log = read_trial(tmp_path / "run" / LOG0)
    assert log["attrs"]["calibration_filled"] == ["fixed_camera.json"]
    assert any(k == "calibration:filled" and d.startswith("fixed_camera.json") for _, k, d in log["events"])
    report = (tmp_path / "run" / "report.md").read_text()
    assert "with `fixed_camera.json` missing there: filled from the simulator's ground truth" in report
    assert run_evaluation(resume=tmp_path / "run", quiet=True, plots=False).ran == 0
