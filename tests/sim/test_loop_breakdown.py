"""The per-component breakdown of a simulated second (``pbhw bench breakdown``)."""

from __future__ import annotations

import itertools
import math

import pytest

from pbhw.sim import loop_breakdown
from pbhw.sim.loop_breakdown import COMPONENTS, ComponentClock


def test_component_time_is_exclusive_of_the_wrapped_calls_it_makes(monkeypatch: pytest.MonkeyPatch) -> None:
    ticks = itertools.count()
    monkeypatch.setattr(loop_breakdown.time, "perf_counter", lambda: float(next(ticks)))  # 1 s per reading
    clock = ComponentClock()
    inner = clock.wrap(lambda: None, "inner")  # readings 1 and 2 inside the outer call: 1 s

    def work() -> None:
        next(ticks)  # 1 s of the outer call's own work
        inner()

    outer = clock.wrap(work, "outer")
    outer()  # readings 0 .. 4: 4 s in all, of which 1 s inside inner
    assert clock.exclusive_s == {"inner": 1.0, "outer": 3.0}
    assert clock.calls == {"inner": 1, "outer": 1}


def test_patching_restores_own_and_inherited_attributes() -> None:
    class Base:
        def f(self) -> int:
            return 1

    class Child(Base):
        def g(self) -> int:
            return 2

    clock, own, inherited = ComponentClock(), Child.__dict__["g"], Base.__dict__["f"]
    with clock.patched(Child, "g", "x"), clock.patched(Child, "f", "y"):
        assert Child().g() == 2 and Child().f() == 1
        assert Child.__dict__["g"] is not own and "f" in Child.__dict__
    assert Child.__dict__["g"] is own and "f" not in Child.__dict__ and Base.__dict__["f"] is inherited
    assert clock.calls == {"x": 1, "y": 1}


def test_a_trial_breakdown_accounts_for_the_whole_wall_time() -> None:
    from pbhw.sim.mock_arm import MockArm

    read_state = MockArm.__dict__["read_state"]
    figures = loop_breakdown.trial_breakdown("open_cap", "scripted")
    assert MockArm.__dict__["read_state"] is read_state  # unpatched afterwards
    shares = [figures[f"{c.replace(' ', '_')}_share"] for c in COMPONENTS]
    assert math.isclose(sum(shares), 1.0, rel_tol=1e-9)
    assert figures["simulated_s"] > 0.5 and figures["real_time_factor"] == pytest.approx(
        figures["simulated_s"] / figures["wall_s"]
    )
    for component in COMPONENTS:  # a trial runs every one of them
        assert figures[f"{component.replace(' ', '_')}_ms_per_sim_s"] > 0, component
    assert all(type(v) is float for v in figures.values())
