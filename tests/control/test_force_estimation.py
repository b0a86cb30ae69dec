"""Contact-force estimation f_c from the arm's external-torque estimate, against MuJoCo's
own contact forces (an independent truth: the solver's constraint forces)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from arm_bench import make_bench

from pbhw.control.force_estimation import ContactForceEstimator, wrench_from_joint_torques
from pbhw.control.kinematics import ArmKinematics
from pbhw.control.osc import CartesianAccelerationController


def _mujoco_force_on_finger(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """Total contact force the table exerts on the finger, world frame, from the solver."""
    total = np.zeros(3)
    f6 = np.zeros(6)
    finger = model.body("finger").id
    for i in range(data.ncon):
        con = data.contact[i]
        b1, b2 = model.geom_bodyid[con.geom1], model.geom_bodyid[con.geom2]
        if finger not in (b1, b2):
            continue
        mujoco.mj_contactForce(model, data, i, f6)
        f_world = con.frame.reshape(3, 3).T @ f6[:3]
        total += f_world if b2 == finger else -f_world
    return total


@pytest.mark.parametrize("push_m_s2", [0.5, 1.0, 1.6])
def test_pressing_the_table_force_estimate_matches_mujoco(kinematics: ArmKinematics, push_m_s2: float) -> None:
    """Finger pressed down on the table with 5-20 N: once settled the filtered estimate is
    within 1 N (or 10 %) of the contact force MuJoCo's solver applies."""
    b = make_bench(kinematics, seed=1)
    b.place(np.array([0.40, 0.25, 0.004]))
    state = b.arm.read_state()
    ctrl = CartesianAccelerationController(kinematics, b.config.control, state.q, state.O_T_EE[:3, :3])
    estimator = ContactForceEstimator(period_s=0.01)
    tau_prev = np.zeros(7)
    est, truth = [], []
    for i in range(2500):
        state = b.arm.read_state()
        dyn = kinematics.compute(state.q, state.dq)
        a = np.array([0.0, 0.0, -push_m_s2 * min(1.0, i / 1000)]) - 60.0 * (dyn.J[:3] @ state.dq)
        tau = np.clip(ctrl.compute(state, a, dyn).tau_Nm, tau_prev - 0.9, tau_prev + 0.9)
        b.arm.write_torque(tau)
        tau_prev = tau
        if i % 10 == 0:  # force features at 100 Hz
            f = estimator.update(dyn.J, state.tau_ext_hat_filtered)
            if i >= 2000:
                est.append(f)
                truth.append(_mujoco_force_on_finger(b.world.model, b.world.data))
    f_est, f_true = np.mean(est, axis=0), np.mean(truth, axis=0)
    assert 5.0 <= np.linalg.norm(f_true) <= 20.0, f"press force {np.linalg.norm(f_true):.1f} N outside 5-20 N"
    err = np.linalg.norm(f_est - f_true)
    assert err <= max(1.0, 0.1 * np.linalg.norm(f_true)), f"estimate {f_est} vs MuJoCo {f_true}"
    assert f_true[2] > 0  # the table pushes the finger up


def test_wrench_inversion_recovers_a_known_wrench(kinematics: ArmKinematics) -> None:
    """tau = J^T F for a known F at random configurations: the damped inverse gives F back."""
    rng = np.random.default_rng(0)
    from pbhw.franka_constants import Q_MAX_RAD, Q_MIN_RAD

    for _ in range(50):
        q = rng.uniform(Q_MIN_RAD + 0.3, Q_MAX_RAD - 0.3)
        J = kinematics.jacobian(q)
        F = rng.normal(0, 10, 6)
        if np.linalg.svd(J, compute_uv=False).min() < 0.05:
            continue
        np.testing.assert_allclose(wrench_from_joint_torques(J, J.T @ F, damping=1e-6), F, atol=1e-5)
