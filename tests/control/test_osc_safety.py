"""Operational-space control reaches targets in the start cube with the orientation held and
no safety intervention; the safety layer's limits each act and are counted."""

from __future__ import annotations

import types

import numpy as np
import pytest
from arm_bench import make_bench

from pbhw.control.kinematics import ArmKinematics
from pbhw.control.osc import CartesianAccelerationController
from pbhw.control.reach import reach_targets
from pbhw.control.safety import SafetyLayer
from pbhw.control.trajectory import rotation_angle_deg
from pbhw.control.workspace import sample_in_cube
from pbhw.franka_constants import Q_READY_RAD
from pbhw.rig_config import SafetyConfig
from pbhw.samples import RobotState


def test_osc_reaches_targets_in_the_start_cube(kinematics: ArmKinematics) -> None:
    """Three seeded targets in the 20 cm cube: final error < 2 mm, orientation drift < 1 deg,
    no safety intervention on this nominal run."""
    b = make_bench(kinematics, seed=7)
    cfg = b.config
    rng = np.random.default_rng(7)
    b.place(sample_in_cube(np.array(cfg.start_cube_center_m), cfg.start_cube_size_m, rng)[0])
    targets = sample_in_cube(np.array(cfg.start_cube_center_m), cfg.start_cube_size_m, rng, 3)
    rig = types.SimpleNamespace(config=cfg, arm=b.arm, kinematics=kinematics)
    results = reach_targets(rig, targets)  # type: ignore[arg-type]
    for r in results:
        assert r.final_error_mm < 2.0, r
        assert r.orientation_drift_deg < 1.0, r
        assert r.interventions == 0, r
    # The targets really were spread over the cube (not a trivial hold).
    assert np.ptp(targets, axis=0).min() > 0.02


def _state_at(
    kin: ArmKinematics,
    q: np.ndarray,
    dq: np.ndarray | None = None,
    tau_prev: np.ndarray | None = None,
    tau_ext: np.ndarray | None = None,
    t: float = 1.0,
) -> RobotState:
    return RobotState(
        time=t,
        host_time=t,
        q=q,
        dq=np.zeros(7) if dq is None else dq,
        tau_J=np.zeros(7),
        tau_J_d=np.zeros(7) if tau_prev is None else tau_prev,
        tau_ext_hat_filtered=np.zeros(7) if tau_ext is None else tau_ext,
        O_T_EE=kin.pose(q),
    )


def test_workspace_box_pushes_back(kinematics: ArmKinematics) -> None:
    """With the end-effector below the box floor, the safety layer adds a force pushing it up
    (through J^T) and counts a workspace intervention."""
    b = make_bench(kinematics)
    b.place(np.array([0.45, 0.0, 0.30]))
    q = b.arm.read_state().q
    cfg = b.config.safety
    import dataclasses

    high_floor = dataclasses.replace(cfg, workspace_min_m=(0.15, -0.45, 0.35))
    safety = SafetyLayer(high_floor, kinematics)
    state = _state_at(kinematics, q)
    res = safety.filter(state, np.zeros(7))
    assert "workspace" in res.interventions and safety.counts["workspace"] == 1
    # The applied torque is J^T of an upward spring force (then rate-limited).
    J = kinematics.jacobian(q)
    depth_m = 0.35 - state.O_T_EE[2, 3]
    assert 0.04 < depth_m < 0.06
    expected = J[:3].T @ np.array([0.0, 0.0, high_floor.workspace_stiffness_N_per_m * depth_m])
    np.testing.assert_allclose(res.tau_Nm, np.clip(expected, -0.99, 0.99), atol=1e-9)


def test_joint_soft_limit_pushes_away(kinematics: ArmKinematics) -> None:
    """A joint inside its soft zone gets a torque pushing it back toward the middle."""
    b = make_bench(kinematics)
    safety = SafetyLayer(b.config.safety, kinematics)
    from pbhw.franka_constants import Q_MAX_RAD, Q_READY_RAD

    q = Q_READY_RAD.copy()
    q[6] = Q_MAX_RAD[6] - 0.05  # 0.05 rad inside the 0.15 rad soft zone (the wrist: EE stays put)
    res = safety.filter(_state_at(kinematics, q), np.zeros(7))
    assert res.interventions == ("joint_limit", "rate_limit")
    assert res.tau_Nm[6] < 0 and np.all(res.tau_Nm[:6] == 0)


def test_watchdog_brakes_on_stale_command(kinematics: ArmKinematics) -> None:
    """A command older than the watchdog timeout is replaced by braking (joint damping)."""
    b = make_bench(kinematics)
    safety = SafetyLayer(b.config.safety, kinematics)
    dq = np.full(7, 0.1)
    state = _state_at(kinematics, Q_READY_RAD, dq=dq, t=1.0)
    res = safety.filter(state, np.full(7, 0.5), command_time_s=1.0 - 0.05)
    assert "watchdog" in res.interventions
    assert np.all(res.tau_Nm < 0)  # opposes the motion
    fresh = safety.filter(state, np.full(7, 0.5), command_time_s=1.0)
    assert "watchdog" not in fresh.interventions
    np.testing.assert_allclose(fresh.tau_Nm, 0.5)


def test_contact_force_limit_latches_a_stop(kinematics: ArmKinematics) -> None:
    """External torques that mean a contact force above the limit latch a stop: commands are
    replaced by braking until reset(), and the event is recorded."""
    b = make_bench(kinematics)
    safety = SafetyLayer(b.config.safety, kinematics)
    J = kinematics.jacobian(Q_READY_RAD)
    tau_ext = J.T @ np.array([0.0, 0.0, 50.0, 0.0, 0.0, 0.0])
    res = safety.filter(_state_at(kinematics, Q_READY_RAD, tau_ext=tau_ext), np.full(7, 0.5))
    assert res.stopped and "contact_force" in res.interventions
    np.testing.assert_allclose(res.contact_force_N, [0.0, 0.0, 50.0], atol=1e-3)
    np.testing.assert_allclose(res.tau_Nm, 0.0)  # braking at rest
    calm = safety.filter(_state_at(kinematics, Q_READY_RAD), np.full(7, 0.5))
    assert calm.stopped and "stopped" in calm.interventions
    safety.reset()
    assert not safety.filter(_state_at(kinematics, Q_READY_RAD), np.full(7, 0.5)).stopped
    assert "contact_force" in {e.kind for e in safety.events}


def test_rotation_angle_is_the_geodesic_distance() -> None:
    c, s = np.cos(0.3), np.sin(0.3)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    assert abs(rotation_angle_deg(np.eye(3), R) - np.degrees(0.3)) < 1e-9


def test_fast_joint_is_braked_before_the_robot_limit(kinematics: ArmKinematics) -> None:
    """A joint above 80 % of Franka's velocity limit gets a torque opposing the excess."""
    b = make_bench(kinematics)
    safety = SafetyLayer(b.config.safety, kinematics)
    from pbhw.franka_constants import DQ_MAX_RAD_S, Q_READY_RAD

    dq = np.zeros(7)
    dq[3] = 0.9 * DQ_MAX_RAD_S[3]
    res = safety.filter(_state_at(kinematics, Q_READY_RAD, dq=dq), np.zeros(7))
    assert "joint_velocity" in res.interventions
    assert res.tau_Nm[3] < 0 and np.all(res.tau_Nm[[0, 1, 2, 4, 5, 6]] == 0)
    slow = safety.filter(_state_at(kinematics, Q_READY_RAD, dq=0.5 * dq), np.zeros(7))
    assert "joint_velocity" not in slow.interventions


@pytest.mark.parametrize("compensation", [1.0, 0.0])
def test_small_acceleration_from_rest_is_tracked_despite_joint_friction(
    kinematics: ArmKinematics, compensation: float
) -> None:
    """A constant 0.3 m/s² commanded from rest: with the model's Coulomb friction fed forward
    the finger covers the kinematic distance a t² / 2 (within 15 %); without it the mock's
    joint friction (the model file's ``frictionloss``) eats most of it. This is what left DMP
    goals 1-2 cm short before the compensation."""
    from arm_bench import make_bench

    b = make_bench(kinematics, control={"coulomb_compensation": compensation})
    p0 = np.array([0.45, 0.0, 0.35])
    b.place(p0)
    state = b.arm.read_state()
    ctrl = CartesianAccelerationController(kinematics, b.config.control, state.q, state.O_T_EE[:3, :3])
    a = np.array([0.3, 0.0, 0.0])
    t_s = 0.4
    start = state.O_T_EE[:3, 3].copy()
    tau_prev = np.zeros(7)
    for _ in range(round(t_s / b.arm.control_period_s)):
        state = b.arm.read_state()
        tau_prev = np.clip(ctrl.compute(state, a).tau_Nm, tau_prev - 0.9, tau_prev + 0.9)
        b.arm.write_torque(tau_prev)
    moved = b.arm.read_state().O_T_EE[0, 3] - start[0]
    ideal = 0.5 * a[0] * t_s**2
    if compensation > 0:
        assert abs(moved - ideal) <= 0.15 * ideal, f"moved {moved * 1e3:.2f} mm, a t²/2 = {ideal * 1e3:.2f} mm"
    else:
        assert moved < 0.7 * ideal, f"without compensation moved {moved * 1e3:.2f} mm of {ideal * 1e3:.2f} mm"


def _with(state: RobotState, field: str, index: int, value: float) -> RobotState:
    """``state`` with one entry of one array field replaced (O_T_EE: a flat index)."""
    import dataclasses

    arr = np.array(getattr(state, field), dtype=float)
    arr.flat[index] = value
    return dataclasses.replace(state, **{field: arr})


@pytest.mark.parametrize(
    ("field", "index", "value"),
    [
        ("q", 3, np.nan),
        ("dq", 1, np.nan),
        ("dq", 5, np.inf),
        ("tau_ext_hat_filtered", 2, np.nan),
        ("tau_ext_hat_filtered", 0, -np.inf),
        ("tau_J_d", 4, np.nan),
        ("O_T_EE", 0, np.nan),  # the rotation block (the workspace check reads only the translation)
        ("O_T_EE", 11, np.nan),  # z of the translation
    ],
)
def test_non_finite_state_is_a_braking_stop(
    kinematics: ArmKinematics, field: str, index: int, value: float, caplog: pytest.LogCaptureFixture
) -> None:
    """A NaN/Inf anywhere in the state the layer reads latches a stop: a 0.5 Nm command does not
    pass, the arm is braked from the previous command at no more than the rate limit per tick,
    the torque sent is finite, and the stop is counted and logged (it used to pass the command
    unchanged: ``NaN > limit`` is false)."""
    b = make_bench(kinematics)
    cfg = b.config.safety
    safety = SafetyLayer(cfg, kinematics)
    tau_prev = np.array([3.0, -2.0, 0.5, 0.0, 1.0, -0.5, 0.2])
    dq = np.full(7, 0.05)
    state = _with(_state_at(kinematics, Q_READY_RAD, dq=dq, tau_prev=tau_prev), field, index, value)
    with caplog.at_level("WARNING", logger="pbhw.control.safety"):
        res = safety.filter(state, np.full(7, 0.5))
    assert res.stopped and safety.stopped
    assert "non_finite_state" in res.interventions and "stopped" in res.interventions
    assert safety.counts["non_finite_state"] == 1
    assert [e.kind for e in safety.events if e.kind == "non_finite_state"] == ["non_finite_state"]
    assert field in safety.stop_cause
    assert any("non_finite_state" in r.getMessage() for r in caplog.records)
    assert np.isfinite(res.tau_Nm).all()
    # Braking (joint damping opposes the motion) from the previous command, rate-limited; where
    # the previous command itself is unknown (NaN tau_J_d), from the layer's own last command (0).
    ref = np.where(np.isfinite(state.tau_J_d), state.tau_J_d, 0.0)
    assert np.abs(res.tau_Nm - ref).max() <= cfg.rate_limit_Nm_per_tick + 1e-12
    brake = -cfg.stop_damping_Nm_s_per_rad * np.where(np.isfinite(state.dq), state.dq, 0.0)
    rate = cfg.rate_limit_Nm_per_tick
    np.testing.assert_allclose(res.tau_Nm, np.clip(brake, ref - rate, ref + rate))
    assert not np.allclose(res.tau_Nm, 0.5)
    # Latched: the next, finite state still brakes until reset().
    calm = safety.filter(_state_at(kinematics, Q_READY_RAD, tau_prev=res.tau_Nm), np.full(7, 0.5))
    assert calm.stopped and "stopped" in calm.interventions
    safety.reset()
    assert not safety.filter(_state_at(kinematics, Q_READY_RAD), np.full(7, 0.5)).stopped


def test_non_finite_state_brakes_even_when_the_controller_command_is_nan(kinematics: ArmKinematics) -> None:
    """With NaN joint positions the controller's torque and model terms are NaN too: the layer
    brakes (finite, within the rate limit) instead of raising on the command."""
    b = make_bench(kinematics)
    cfg = b.config.safety
    safety = SafetyLayer(cfg, kinematics)
    state = _with(_state_at(kinematics, Q_READY_RAD, tau_prev=np.full(7, 2.0)), "q", 0, np.nan)
    dyn = kinematics.compute(state.q, state.dq)
    ctrl = CartesianAccelerationController(kinematics, b.config.control, Q_READY_RAD)
    cmd = ctrl.compute(state, np.zeros(3), dyn)
    res = safety.filter(state, cmd.tau_Nm, dynamics=dyn)
    assert res.stopped and "non_finite_state" in res.interventions
    np.testing.assert_allclose(res.tau_Nm, 2.0 - cfg.rate_limit_Nm_per_tick)
    assert safety.counts["invalid"] == 0


def test_non_finite_model_terms_are_a_stop(kinematics: ArmKinematics) -> None:
    """A finite state with NaN model terms from the controller (the contact-force estimate is
    NaN, so ``norm > limit`` is false) is a stop too."""
    b = make_bench(kinematics)
    safety = SafetyLayer(b.config.safety, kinematics)
    state = _state_at(kinematics, Q_READY_RAD)
    dyn = kinematics.compute(state.q, state.dq)
    Lambda = dyn.Lambda.copy()
    Lambda[0, 0] = np.nan
    res = safety.filter(state, np.full(7, 0.5), dynamics=dyn._replace(Lambda=Lambda))
    assert res.stopped and "non_finite_state" in res.interventions
    np.testing.assert_allclose(res.tau_Nm, 0.0)


def test_the_nominal_fast_path_agrees_with_every_check_in_order(kinematics: ArmKinematics) -> None:
    """Random states and commands around every limit (soft joint zone, joint speed, workspace,
    torque and rate limits, contact force, watchdog, NaN): ``filter`` (compiled nominal tick,
    else the full path) returns exactly what the full path alone returns, and counts the same."""
    rng = np.random.default_rng(11)
    base = SafetyConfig()
    fast, full = SafetyLayer(base, kinematics), SafetyLayer(base, kinematics)
    took_fast = 0
    for i in range(600):
        q = Q_READY_RAD + rng.normal(0.0, 0.3, 7)
        if i % 7 == 0:  # into a soft joint zone
            q[i % 7] = fast.soft_max[i % 7] + rng.normal(0.0, 0.01)
        dq = rng.normal(0.0, 0.5, 7) * (4.0 if i % 5 == 0 else 1.0)
        tau_prev = rng.normal(0.0, 5.0, 7)
        step = rng.choice([0.5, 0.98, 0.99, 0.991, 1.5])
        tau = tau_prev + rng.uniform(-step, step, 7)
        if i % 11 == 0:
            tau[3] = base.torque_limit_Nm[3] + rng.normal(0.0, 0.5)
        tau_ext = rng.normal(0.0, 1.0, 7) * (20.0 if i % 3 == 0 else 1.0)
        if i % 97 == 0:
            tau_ext[2] = np.nan
        state = _state_at(kinematics, q, dq, tau_prev, tau_ext, t=1.0 + 1e-3 * i)
        dyn = kinematics.compute(state.q, state.dq)
        command_time = None if i % 4 else state.time - rng.choice([0.0, 0.01, 0.019999, 0.03])
        a = fast.filter(state, tau, command_time_s=command_time, dynamics=dyn)
        b = full._filter_full(state, tau, command_time, dyn)
        took_fast += not a.interventions
        np.testing.assert_array_equal(a.tau_Nm, b.tau_Nm)
        np.testing.assert_array_equal(a.contact_force_N, b.contact_force_N)
        assert (a.interventions, a.stopped) == (b.interventions, b.stopped), i
        assert fast.counts == full.counts and fast.events == full.events
        if a.stopped:  # clear the latch on both (as after a retraction) to keep exploring
            fast.reset()
            full.reset()
    assert 100 < took_fast < 500  # both paths were exercised
