"""The mock arm enforces libfranka's torque contract, and the safety layer keeps commands
inside it."""

from __future__ import annotations

import numpy as np
import pytest
from arm_bench import ArmBench, make_bench

from pbhw.control.kinematics import ArmKinematics
from pbhw.control.safety import SafetyLayer
from pbhw.errors import (
    CommunicationError,
    InvalidCommandError,
    NotConnectedError,
    ReflexError,
    TorqueDiscontinuityError,
    TorqueLimitError,
)
from pbhw.samples import RobotMode


def test_torque_step_straight_to_arm_raises_discontinuity(bench: ArmBench) -> None:
    """A 5 Nm step in one tick is a controller_torque_discontinuity; the arm then stops and
    refuses commands until recover()."""
    arm = bench.arm
    arm.read_state()
    tau = np.zeros(7)
    tau[0] = 5.0
    with pytest.raises(TorqueDiscontinuityError, match="joint 1"):
        arm.write_torque(tau)
    state = arm.read_state()
    assert state.robot_mode is RobotMode.REFLEX
    assert state.last_error == "controller_torque_discontinuity"
    np.testing.assert_array_equal(state.tau_J_d, np.zeros(7))  # the bad command was not applied
    with pytest.raises(TorqueDiscontinuityError):
        arm.write_torque(np.zeros(7))
    arm.recover()
    arm.read_state()
    arm.write_torque(np.zeros(7))
    assert arm.read_state().robot_mode is RobotMode.MOVE


def test_torque_step_through_safety_is_ramped(bench: ArmBench) -> None:
    """The same 5 Nm step through the safety layer reaches the arm at <= 1 Nm per tick, with
    no error, and arrives within 6 ticks; tau_J_d echoes each command."""
    arm = bench.arm
    safety = SafetyLayer(bench.config.safety, bench.kin)
    target = np.zeros(7)
    target[0] = 5.0
    sent = [np.zeros(7)]
    for _ in range(8):
        state = arm.read_state()
        np.testing.assert_array_equal(state.tau_J_d, sent[-1])
        result = safety.filter(state, target)
        arm.write_torque(result.tau_Nm)
        sent.append(result.tau_Nm)
    steps = np.abs(np.diff(np.array(sent), axis=0))
    assert steps.max() <= 1.0
    np.testing.assert_allclose(sent[6], target)
    assert safety.counts["rate_limit"] == 5  # 0.99 Nm per tick: 5 limited ticks, then 5 Nm
    assert arm.health().ok


def test_bad_commands_never_reach_the_arm(bench: ArmBench) -> None:
    """NaN, Inf and wrong-length commands raise InvalidCommandError naming the problem, at the
    safety layer and at the arm, and the previous command stays in force."""
    arm = bench.arm
    safety = SafetyLayer(bench.config.safety, bench.kin)
    state = arm.read_state()
    good = np.full(7, 0.5)
    arm.write_torque(good)
    state = arm.read_state()
    bad_nan = good.copy()
    bad_nan[3] = np.nan
    for bad, pattern in (
        (bad_nan, "NaN/Inf at joints \\[4\\]"),
        (np.ones(6), "shape"),
        (np.full(7, np.inf), "NaN/Inf"),
    ):
        with pytest.raises(InvalidCommandError, match=pattern):
            safety.filter(state, bad)
        with pytest.raises(InvalidCommandError, match=pattern):
            arm.write_torque(bad)
    assert safety.counts["invalid"] == 3
    arm.write_torque(good)
    np.testing.assert_array_equal(arm.read_state().tau_J_d, good)


def test_torque_beyond_limit_is_refused(kinematics: ArmKinematics) -> None:
    """A command beyond a joint's torque limit (12 Nm on joint 7) stops the arm."""
    b = make_bench(kinematics)
    # Heavy damping on joint 7 of this test's world keeps it from spinning up while the
    # command ramps (the velocity limit would stop the arm first).
    b.world.model.dof_damping[b.world.arm_dof_adr[6]] = 1e4
    tau = np.zeros(7)
    for k in range(13):
        b.arm.read_state()
        tau[6] = min(k + 1.0, 12.5)
        if tau[6] > 12.0:
            with pytest.raises(TorqueLimitError, match="joint 7"):
                b.arm.write_torque(tau)
            break
        b.arm.write_torque(tau)
    assert not b.arm.health().ok


def test_twenty_missed_commands_stop_the_arm(bench: ArmBench) -> None:
    """Each tick without a command reuses the last one; 20 in a row stop the arm."""
    arm = bench.arm
    arm.read_state()
    arm.write_torque(np.full(7, 0.3))
    arm.read_state()  # the tick that uses the command
    for _ in range(19):  # 19 ticks without a command: the previous one is reused
        state = arm.read_state()
        np.testing.assert_array_equal(state.tau_J_d, np.full(7, 0.3))
    assert state.robot_mode is RobotMode.MOVE
    state = arm.read_state()  # the 20th missed tick
    assert state.last_error == "communication_constraints_violation"
    with pytest.raises(CommunicationError):
        arm.write_torque(np.zeros(7))


def test_injected_reflex_holds_until_recover(kinematics: ArmKinematics) -> None:
    """A reflex injected from config at t=0.05 s stops the arm (brakes hold the joints),
    every write raises ReflexError until recover()."""
    b = make_bench(kinematics, faults=[{"device": "arm", "kind": "reflex", "start_s": 0.05, "duration_s": 1.0}])
    arm = b.arm
    for _ in range(49):
        arm.read_state()
        arm.write_torque(np.zeros(7))
    state = arm.read_state()
    assert state.robot_mode is RobotMode.REFLEX
    held = state.q.copy()
    with pytest.raises(ReflexError, match="recover"):
        arm.write_torque(np.zeros(7))
    for _ in range(100):
        state = arm.read_state()
    np.testing.assert_allclose(state.q, held, atol=1e-4)  # brakes: joints do not move
    arm.recover()
    arm.read_state()
    arm.write_torque(np.zeros(7))  # accepted again; the reflex fires once per window
    assert arm.read_state().robot_mode is RobotMode.MOVE
    assert arm.health().counters["reflexes"] == 1


def test_contact_beyond_threshold_triggers_reflex(kinematics: ArmKinematics) -> None:
    """Pressing the finger into the table harder than the Cartesian collision threshold
    (lowered to 8 N here) triggers the robot's reflex."""
    b = make_bench(kinematics, arm={"collision_force_threshold_N": 8.0})
    b.place(np.array([0.40, 0.25, 0.004]))
    from pbhw.control.osc import CartesianAccelerationController

    state = b.arm.read_state()
    ctrl = CartesianAccelerationController(kinematics, b.config.control, state.q, state.O_T_EE[:3, :3])
    tau_prev = np.zeros(7)
    with pytest.raises(ReflexError, match="contact force"):
        for i in range(3000):
            state = b.arm.read_state()
            push = np.array([0.0, 0.0, -3.0 * min(1.0, i / 1000)])
            cmd = ctrl.compute(state, push - 60.0 * (b.kin.jacobian(state.q)[:3] @ state.dq))
            tau = np.clip(cmd.tau_Nm, tau_prev - 0.9, tau_prev + 0.9)
            b.arm.write_torque(tau)
            tau_prev = tau


def test_zero_torque_holds_still_and_is_deterministic(kinematics: ArmKinematics) -> None:
    """The robot adds gravity itself: with zero command the arm stays put. The same seed
    gives bit-identical states (noise included), another seed different noise."""

    def run(seed: int) -> np.ndarray:
        b = make_bench(kinematics, seed=seed)
        q0 = b.arm.read_state().q
        rows = []
        for _ in range(500):
            b.arm.write_torque(np.zeros(7))
            s = b.arm.read_state()
            rows.append(np.concatenate((s.q, s.tau_J, s.tau_ext_hat_filtered)))
        assert np.abs(rows[-1][:7] - q0).max() < 1e-3
        return np.array(rows)

    a, b, c = run(3), run(3), run(4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_not_connected_is_a_clear_error(kinematics: ArmKinematics) -> None:
    b = make_bench(kinematics)
    b.arm.close()
    with pytest.raises(NotConnectedError, match="arm is not connected"):
        b.arm.read_state()


_NOT_REAL_FLOATS = [
    pytest.param(["0"] * 7, id="strings"),
    pytest.param(np.array(["0.5"] * 7), id="string-array"),
    pytest.param(np.zeros(7, dtype=complex), id="complex-array"),
    pytest.param([0.0] * 6 + [1j], id="complex-in-list"),
    pytest.param(np.zeros(7, dtype=bool), id="bool-array"),
    pytest.param([False] * 7, id="bool-list"),
    pytest.param([0.0] * 6 + [True], id="bool-in-float-list"),
    pytest.param(np.array([0.0] * 7, dtype=object), id="object-array"),
    pytest.param(np.zeros((7, 1)), id="column"),
    pytest.param(0.0, id="scalar"),
]


@pytest.mark.parametrize("bad", _NOT_REAL_FLOATS)
def test_arm_accepts_only_real_float_torques(bench: ArmBench, bad: object) -> None:
    """Strings, complex numbers, bools, objects and wrong shapes are not torques: the mock arm
    refuses them with InvalidCommandError (never applied) as the real driver does (the same
    validation function), and the safety layer refuses them too."""
    arm = bench.arm
    safety = SafetyLayer(bench.config.safety, bench.kin)
    state = arm.read_state()
    good = np.full(7, 0.5)
    arm.write_torque(good)
    state = arm.read_state()
    with pytest.raises(InvalidCommandError, match=r"real|shape"):
        arm.write_torque(bad)  # type: ignore[arg-type]
    with pytest.raises(InvalidCommandError, match=r"real|shape"):
        safety.filter(state, bad)  # type: ignore[arg-type]
    np.testing.assert_array_equal(arm.read_state().tau_J_d, good)  # the previous command stays in force
    assert arm.health().ok


@pytest.mark.parametrize(
    "good",
    [
        pytest.param([0.25] * 7, id="float-list"),
        pytest.param(np.full(7, 0.25, dtype=np.float32), id="float32"),
        pytest.param([0, 0, 0, 0, 0, 0, 1], id="int-list"),
    ],
)
def test_arm_accepts_real_numbers(bench: ArmBench, good: object) -> None:
    """Real numbers in any float or integer form are torques (converted to float64)."""
    arm = bench.arm
    arm.read_state()
    arm.write_torque(good)  # type: ignore[arg-type]
    np.testing.assert_array_equal(arm.read_state().tau_J_d, np.asarray(good, dtype=float))


def _franka_test_doubles():  # type: ignore[no-untyped-def]
    """The real driver's vendor test doubles (tests/drivers/test_franka_arm.py)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parent / "drivers" / "test_franka_arm.py"
    spec = importlib.util.spec_from_file_location("_franka_arm_doubles", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("bad", _NOT_REAL_FLOATS)
def test_real_driver_refuses_the_same_torques(bad: object) -> None:
    """The bench driver (against its pylibfranka test double) refuses the same commands
    before anything is sent, and keeps running."""
    doubles = _franka_test_doubles()
    arm, fake = doubles.fr3_arm()
    with arm:
        arm.read_state()
        with pytest.raises(InvalidCommandError, match=r"real|shape"):
            arm.write_torque(bad)
        assert fake.robot.sent == [] and arm.error is None
