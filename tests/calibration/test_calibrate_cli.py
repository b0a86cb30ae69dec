"""``pbhw calibrate``: every sub-command answers --help with --out and --seed."""

from __future__ import annotations

import pytest

from pbhw.cli.main import main

CAMERA_COMMANDS = (["intrinsics"], ["handeye"], ["fixed"], ["triangulation"])


@pytest.mark.parametrize("command", CAMERA_COMMANDS, ids=lambda c: c[0])
def test_help_answers(command: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["calibrate", *command, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "--out" in out and "--seed" in out and "--rig" in out


def test_calibrate_lists_its_commands(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["calibrate", "--help"])
    out = capsys.readouterr().out
    for name in ("intrinsics", "handeye", "fixed", "triangulation"):
        assert name in out


def test_unknown_camera_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["calibrate", "intrinsics", "--camera", "kinect"])
    assert exc.value.code == 2
    assert "invalid choice: 'kinect'" in capsys.readouterr().err
