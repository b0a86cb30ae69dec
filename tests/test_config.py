"""Bad configuration gets a clear error naming the field and the valid range or options."""

from __future__ import annotations

from pathlib import Path

import pytest

import pbhw
from pbhw.errors import ConfigError
from pbhw.rig import resolve_config
from pbhw.rig_config import default_config_path


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "rig.toml"
    path.write_text(default_config_path("sim").read_text() + "\n" + text)
    return path


def test_unknown_task_names_field_and_options() -> None:
    with pytest.raises(
        ConfigError, match=r"task: 'open_door' is not one of \['open_cap', 'turn_dial', 'turn_breaker'\]"
    ):
        pbhw.open_rig("sim", task="open_door")


def test_wrong_unit_suggests_the_right_key(tmp_path: Path) -> None:
    text = default_config_path("sim").read_text().replace("control_period_s = 0.001", "control_period_ms = 1.0")
    path = tmp_path / "rig.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=r"arm.control_period_ms: unknown key; did you mean 'control_period_s'"):
        resolve_config(path)


def test_missing_required_key(tmp_path: Path) -> None:
    path = _write(tmp_path, '[[faults]]\nkind = "drop"\n')
    with pytest.raises(ConfigError, match=r"faults\[0\]\.device: missing required key"):
        resolve_config(path)


def test_out_of_range_names_the_range(tmp_path: Path) -> None:
    text = default_config_path("sim").read_text().replace("rate_Hz = 33.0", "rate_Hz = 0.0", 1)
    path = tmp_path / "rig.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=r"finger_camera.rate_Hz: 0.0 is out of range \[0.1, 240.0\]"):
        resolve_config(path)


def test_wrong_type_and_cross_field_checks(tmp_path: Path) -> None:
    text = default_config_path("sim").read_text().replace("seed = 0", 'seed = "zero"')
    (tmp_path / "a.toml").write_text(text)
    with pytest.raises(ConfigError, match="seed: expected an integer"):
        resolve_config(tmp_path / "a.toml")
    text = (
        default_config_path("sim")
        .read_text()
        .replace("workspace_min_m = [0.15, -0.45, 0.02]", "workspace_min_m = [0.9, -0.45, 0.02]")
    )
    (tmp_path / "b.toml").write_text(text)
    with pytest.raises(ConfigError, match=r"safety.workspace_min_m\[0\]: 0.9 must be < workspace_max_m\[0\]"):
        resolve_config(tmp_path / "b.toml")


def test_not_a_rig_kind_or_file() -> None:
    with pytest.raises(ConfigError, match="neither a rig kind"):
        resolve_config("lab")
    with pytest.raises(ConfigError, match="config file not found"):
        resolve_config("/nonexistent/rig.toml")


def test_replace_validates_nested_faults() -> None:
    """Faults given in code are checked like faults from a file."""
    from pbhw.rig_config import FaultConfig

    config = resolve_config("sim")
    with pytest.raises(ConfigError, match=r"faults\[0\]\.kind: 'explode' is not one of"):
        config.replace(faults=(FaultConfig(device="arm", kind="explode"),))
