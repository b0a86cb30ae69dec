"""FaultInjector semantics (windows, probabilities, determinism, onset) and the DelayLine."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import pytest

from pbhw.errors import ConfigError
from pbhw.rig_config import FaultConfig, default_config_path, load_rig_config
from pbhw.sim.faults import DelayLine, FaultInjector, device_rng
from pbhw.sim.world import SimWorld


def fault(kind: str, device: str = "finger_camera", **kw: float) -> FaultConfig:
    return FaultConfig(device=device, kind=kind, **kw)


def rng_state(rng: np.random.Generator) -> Mapping[str, Any]:
    return rng.bit_generator.state


def test_a_fault_is_active_in_its_half_open_window_only() -> None:
    inj = FaultInjector([fault("freeze", start_s=1.0, duration_s=0.5)], "finger_camera", np.random.default_rng(0))
    assert inj.active("freeze", 0.999) is None
    assert inj.active("freeze", 1.0) is not None
    assert inj.active("freeze", 1.499) is not None
    assert inj.active("freeze", 1.5) is None
    assert inj.frozen(1.2) and not inj.frozen(2.0)
    assert inj.active("drop", 1.2) is None  # another kind


def test_only_the_faults_of_the_named_device_are_kept() -> None:
    faults = [fault("drop"), fault("disconnect", device="board"), fault("late", delay_s=0.01)]
    inj = FaultInjector(faults, "finger_camera", np.random.default_rng(0))
    assert [f.kind for f in inj.faults] == ["drop", "late"]
    assert not inj.disconnected(0.0)
    assert FaultInjector(faults, "arm", np.random.default_rng(0)).empty


def test_certain_outcomes_draw_nothing_from_the_stream() -> None:
    rng = np.random.default_rng(1)
    before = rng_state(rng)
    faults = [fault("drop", start_s=0.0, duration_s=1.0), fault("freeze", probability=0.0), fault("late", delay_s=0.02)]
    inj = FaultInjector(faults, "finger_camera", rng)
    assert all(inj.drops(t) for t in np.linspace(0.0, 0.99, 50))
    assert not inj.drops(1.0)
    assert inj.delay_s(0.5) == 0.02
    assert not inj.frozen(0.5)  # probability 0: the window never happens
    assert rng_state(rng) == before


def test_per_event_faults_draw_per_sample_deterministically() -> None:
    def pattern(seed: int) -> list[bool]:
        inj = FaultInjector([fault("drop", probability=0.3)], "finger_camera", np.random.default_rng(seed))
        return [inj.drops(t) for t in np.arange(4000) * 1e-3]

    a = pattern(42)
    assert a == pattern(42)
    assert a != pattern(43)
    assert np.mean(a) == pytest.approx(0.3, abs=0.03)


def test_episode_faults_are_drawn_once_per_window() -> None:
    occurred = []
    for seed in range(400):
        inj = FaultInjector(
            [fault("disconnect", start_s=1.0, duration_s=1.0, probability=0.25)],
            "finger_camera",
            np.random.default_rng(seed),
        )
        states = {inj.disconnected(t) for t in np.linspace(1.0, 1.99, 20)}
        assert len(states) == 1  # the whole window, or none of it
        assert inj.in_window("disconnect", 1.5) is not None  # the window test ignores the draw
        occurred.append(states.pop())
    assert np.mean(occurred) == pytest.approx(0.25, abs=0.06)


def test_onset_reports_each_window_once() -> None:
    faults = [fault("reflex", device="arm", start_s=0.5, duration_s=0.1), fault("reflex", device="arm", start_s=2.0)]
    inj = FaultInjector(faults, "arm", np.random.default_rng(0), allowed_kinds=("reflex",))
    assert inj.onset("reflex", 0.4) is None
    first = inj.onset("reflex", 0.5)
    assert first is not None and first.start_s == 0.5
    assert inj.onset("reflex", 0.55) is None
    assert inj.active("reflex", 0.55) is first  # still in effect, but already reported
    second = inj.onset("reflex", 2.5)
    assert second is not None and second.start_s == 2.0
    assert inj.onset("reflex", 3.0) is None


def test_kinds_are_checked() -> None:
    with pytest.raises(ConfigError, match="reflex"):
        FaultInjector([fault("reflex")], "finger_camera", np.random.default_rng(0), allowed_kinds=("drop",))
    inj = FaultInjector([], "finger_camera", np.random.default_rng(0))
    with pytest.raises(ValueError, match="valid kinds"):
        inj.active("explode", 0.0)


def test_delay_line_releases_in_due_order_and_keeps_ties_in_push_order() -> None:
    line: DelayLine[str] = DelayLine()
    line.push("b", 0.2)
    line.push("a", 0.1)
    line.push("c", 0.2)
    assert line.pop_due(0.05) == []
    assert line.pop_due(0.1) == ["a"]
    assert len(line) == 2
    assert line.pop_due(1.0) == ["b", "c"]
    line.push("d", 0.3)
    line.clear()
    assert line.pop_due(1.0) == []


def test_device_rng_is_the_world_stream_or_a_seeded_derivation() -> None:
    config = load_rig_config(default_config_path("sim")).replace(seed=11)
    world = SimWorld(config)
    assert device_rng(world, "board") is world.rngs["board"]
    a = device_rng(world, "extra_camera").random(3)
    b = device_rng(SimWorld(config), "extra_camera").random(3)
    c = device_rng(SimWorld(config.replace(seed=12)), "extra_camera").random(3)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
