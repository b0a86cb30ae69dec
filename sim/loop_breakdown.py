"""Where a simulated second goes: one sim trial of the evaluation's protocol, its wall time split
by component (exclusive of what each calls: rendering inside a camera tick counts as rendering,
not as the camera mock).

The components are timed by wrapping their entry points for the length of the run; the
wrappers cost about a microsecond a call, which lands in the caller's share. Figures are wall
milliseconds per simulated second, and each component's share of the trial's wall time.

    python -m pbhw.sim.loop_breakdown [--task open_cap] [--method blend-state] [--json F]
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

import mujoco

COMPONENTS = (
    "physics", "mock devices", "kinematics", "control", "safety", "rendering", "noise", "sensing", "policy",
    "logging", "other",
)  # fmt: skip
"""The breakdown's rows; ``other`` is the rest (the trial protocol, the Python in between)."""


class ComponentClock:
    """Exclusive wall time per component of wrapped callables (a call's time minus that of the
    wrapped calls it makes)."""

    def __init__(self) -> None:
        self.exclusive_s: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self._children_s: list[float] = []

    def wrap(self, fn: Callable[..., Any], component: str) -> Callable[..., Any]:
        """``fn`` timed as ``component``."""
        clock, stack = time.perf_counter, self._children_s

        @functools.wraps(fn)
        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = clock()
            stack.append(0.0)
            try:
                return fn(*args, **kwargs)
            finally:
                elapsed = clock() - t0
                self.exclusive_s[component] += elapsed - stack.pop()
                self.calls[component] += 1
                if stack:
                    stack[-1] += elapsed

        return timed

    @contextmanager
    def patched(self, owner: Any, name: str, component: str) -> Iterator[None]:
        """``owner.name`` (a class's method or a module's function) timed while inside."""
        own = owner.__dict__.get(name)
        setattr(owner, name, self.wrap(getattr(owner, name), component))
        try:
            yield
        finally:
            if own is None:
                delattr(owner, name)
            else:
                setattr(owner, name, own)


def _targets() -> list[tuple[Any, str, str]]:
    """(owner, attribute, component) of every timed entry point."""
    from pbhw.control.kinematics import ArmKinematics
    from pbhw.control.osc import CartesianAccelerationController
    from pbhw.control.safety import SafetyLayer
    from pbhw.evaluation.trial_log import TrialLogWriter
    from pbhw.sensing.pipeline import SensingPipeline
    from pbhw.sim import mock_camera
    from pbhw.sim.camera_renderer import CameraRenderer
    from pbhw.sim.mock_arm import MockArm
    from pbhw.sim.mock_board import MockSensorBoard

    return [
        (mujoco, "mj_step", "physics"), (mujoco, "mj_forward", "physics"),
        (MockArm, "read_state", "mock devices"), (MockArm, "write_torque", "mock devices"),
        (MockSensorBoard, "_on_tick", "mock devices"), (mock_camera.MockRgbCamera, "_on_tick", "mock devices"),
        (ArmKinematics, "compute", "kinematics"), (CartesianAccelerationController, "compute", "control"),
        (SafetyLayer, "filter", "safety"),
        (CameraRenderer, "update", "rendering"), (CameraRenderer, "render", "rendering"),
        (mock_camera.MockRgbCamera, "_add_noise", "noise"),
        (SensingPipeline, "update", "sensing"),
        (TrialLogWriter, "append", "logging"), (TrialLogWriter, "event", "logging"),
        (TrialLogWriter, "close", "logging"),
    ]  # fmt: skip


def trial_breakdown(task: str = "open_cap", method: str = "blend-state", seed: int = 0) -> dict[str, float]:
    """One sim trial (the evaluation's start ``seed``, trial 0) split by component: per
    component ``<name>_ms_per_sim_s`` and ``<name>_share``; with ``simulated_s``, ``wall_s``
    and ``real_time_factor`` (simulated over wall seconds)."""
    from pbhw.evaluation.protocol import TrialSpec
    from pbhw.evaluation.trial_runner import run_trial
    from pbhw.policy.interface import load_policy
    from pbhw.rig import open_rig, resolve_config

    clock = ComponentClock()
    policy = load_policy(method, task)
    with tempfile.TemporaryDirectory(prefix="pbhw-breakdown-") as tmp:
        spec = TrialSpec(task=task, method=method, ablation="all", index=0, run_seed=seed, rig="sim",
                         log_path=str(Path(tmp) / "trial.h5"))  # fmt: skip
        config = resolve_config("sim", task=task, seed=spec.trial_seed)
        # Warm-up, untimed: this process's first trial loads the compiled kernels and imports
        # modules on first use (once per evaluation worker, not per trial).
        with open_rig(config=config) as rig:
            run_trial(rig, dataclasses.replace(spec, log_path=str(Path(tmp) / "warm-up.h5")), policy)
        policy.act = clock.wrap(policy.act, "policy")  # type: ignore[method-assign]
        with open_rig(config=config) as rig, ExitStack() as patches:
            for owner, name, component in _targets():
                patches.enter_context(clock.patched(owner, name, component))
            t0 = time.perf_counter()
            run_trial(rig, spec, policy)
            wall_s = time.perf_counter() - t0
            simulated_s = rig.arm.control_period_s * _ticks(rig)
    timed = sum(clock.exclusive_s.values())
    clock.exclusive_s["other"] = max(0.0, wall_s - timed)
    out: dict[str, float] = {"simulated_s": simulated_s, "wall_s": wall_s, "real_time_factor": simulated_s / wall_s}
    for name in COMPONENTS:
        out[f"{name.replace(' ', '_')}_ms_per_sim_s"] = 1e3 * clock.exclusive_s[name] / simulated_s
        out[f"{name.replace(' ', '_')}_share"] = clock.exclusive_s[name] / wall_s
    return out


def _ticks(rig: Any) -> int:
    """Control ticks the mock arm has run (one per ``read_state``)."""
    return int(rig.arm.health().counters["ticks"])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pbhw.sim.loop_breakdown", description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="open_cap")
    parser.add_argument("--method", default="blend-state")
    parser.add_argument("--seed", type=int, default=0, help="the evaluation's run seed; trial 0 (default 0)")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args(argv)
    from pbhw.evaluation.trial_dispatch import quiet_safety_log

    quiet_safety_log()
    figures = trial_breakdown(args.task, args.method, args.seed)
    print(f"{args.task} / {args.method}: {figures['simulated_s']:.2f} s simulated in {figures['wall_s']:.2f} s "
          f"({figures['real_time_factor']:.2f}x real time)")  # fmt: skip
    for name in COMPONENTS:
        key = name.replace(" ", "_")
        print(f"  {name:<13} {figures[key + '_ms_per_sim_s']:8.1f} ms per simulated s  {figures[key + '_share']:6.1%}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(figures, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
