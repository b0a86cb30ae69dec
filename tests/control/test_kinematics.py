"""Pinocchio (pbhw.control.kinematics, from the exported arm.xml) against MuJoCo (the exported scene.xml).

DESIGN.md: "the arm's MJCF is the single source of kinematics and dynamics ... tests hold
Pinocchio and MuJoCo to agree to numerical precision". MuJoCo is the independent truth here:
every quantity ``ArmKinematics`` returns is compared with MuJoCo's own computation on the task
scene the simulator runs (which also carries the task object's DoF, so the arm's entries are
picked out by the joints' qpos/dof addresses).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import pytest

from pbhw.control.kinematics import ArmKinematics
from pbhw.errors import PbhwError
from pbhw.franka_constants import (
    ARM_BODIES,
    DOF,
    DQ_MAX_RAD_S,
    EE_SITE,
    FLANGE_SITE,
    JOINT_NAMES,
    Q_MAX_RAD,
    Q_MIN_RAD,
    Q_READY_RAD,
)
from pbhw.sim.scene import export_scene

TASKS = ("open_cap", "turn_dial", "turn_breaker")
N_STATES = 200  # random (q, dq) per task scene
SEED = 20240611
TOL = 1e-8  # "agree to 1e-8": positions [m], rotations, Jacobians, mass matrix, torques [Nm]
IK_TOL = 1e-6  # pose(ik(target)) == target, [m] and rotation-matrix entries
FD_STEP = 1e-6  # finite-difference step for J_dot dq [s]
EPS = np.finfo(float).eps


@dataclass
class Pair:
    """Pinocchio on arm.xml and MuJoCo on scene.xml of one exported task."""

    kin: ArmKinematics
    m: mujoco.MjModel
    d: mujoco.MjData
    qadr: np.ndarray  # arm joints' qpos addresses in the scene
    dadr: np.ndarray  # arm joints' dof addresses in the scene
    obj_dofs: np.ndarray  # the scene's dofs that are not the arm's
    arm_path: Path
    scene_path: Path

    def set_state(self, q: np.ndarray, dq: np.ndarray, q_obj: np.ndarray | None = None) -> None:
        """Put the scene in state (q, dq) of the arm (object at ``q_obj``) and run mj_forward."""
        m, d = self.m, self.d
        mujoco.mj_resetData(m, d)
        if q_obj is not None:
            d.qpos[:] = q_obj
        d.qpos[self.qadr] = q
        d.qvel[self.dadr] = dq
        mujoco.mj_forward(m, d)


def _arm_addresses(m: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    ids = [m.joint(name).id for name in JOINT_NAMES]
    return np.array(m.jnt_qposadr[ids]), np.array(m.jnt_dofadr[ids])


@pytest.fixture(scope="module", params=TASKS)
def pair(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Pair:
    scene_path, arm_path = export_scene(request.param, tmp_path_factory.mktemp(request.param))
    m = mujoco.MjModel.from_xml_path(str(scene_path))
    qadr, dadr = _arm_addresses(m)
    obj_dofs = np.setdiff1d(np.arange(m.nv), dadr)
    return Pair(ArmKinematics(arm_path), m, mujoco.MjData(m), qadr, dadr, obj_dofs, arm_path, scene_path)


def _states(m: mujoco.MjModel, n: int = N_STATES, seed: int = SEED):
    """n random arm states within the joint and velocity limits, the object at a random pose
    in its range (it must not matter to the arm)."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        q = rng.uniform(Q_MIN_RAD, Q_MAX_RAD)
        dq = rng.uniform(-DQ_MAX_RAD_S, DQ_MAX_RAD_S)
        q_obj = m.qpos0.copy()
        for j in range(m.njnt):
            if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE and m.jnt_limited[j]:
                q_obj[m.jnt_qposadr[j]] = rng.uniform(*m.jnt_range[j])
        yield q, dq, q_obj


def _site_jacobian(p: Pair, site: str) -> np.ndarray:
    jacp = np.zeros((3, p.m.nv))
    jacr = np.zeros((3, p.m.nv))
    mujoco.mj_jacSite(p.m, p.d, jacp, jacr, p.m.site(site).id)
    return np.vstack((jacp, jacr))


def _full_mass_matrix(p: Pair) -> np.ndarray:
    M = np.zeros((p.m.nv, p.m.nv))
    mujoco.mj_fullM(p.m, p.d, M)
    return M


# -- model parameters ---------------------------------------------------------------------


def test_joint_limits_equal_franka(pair: Pair) -> None:
    """Joint 1-7 limits in arm.xml (as MuJoCo and as Pinocchio read it) and in scene.xml are
    Franka's datasheet limits (franka_constants.Q_MIN_RAD / Q_MAX_RAD), and are enforced."""
    arm = mujoco.MjModel.from_xml_path(str(pair.arm_path))
    for model in (arm, pair.m):
        ids = [model.joint(name).id for name in JOINT_NAMES]
        assert model.jnt_limited[ids].all()
        np.testing.assert_allclose(model.jnt_range[ids, 0], Q_MIN_RAD, rtol=0, atol=1e-12)
        np.testing.assert_allclose(model.jnt_range[ids, 1], Q_MAX_RAD, rtol=0, atol=1e-12)
    pin_model = pair.kin.model
    assert list(pin_model.names)[1:] == list(JOINT_NAMES)  # Pinocchio's q order is joint1..7
    np.testing.assert_allclose(pin_model.lowerPositionLimit, Q_MIN_RAD, rtol=0, atol=1e-12)
    np.testing.assert_allclose(pin_model.upperPositionLimit, Q_MAX_RAD, rtol=0, atol=1e-12)


def test_joint_armature_damping_friction_agree(pair: Pair) -> None:
    """Pinocchio's armature (reflected rotor inertia, part of both mass matrices), damping and
    friction are MuJoCo's dof_armature / dof_damping / dof_frictionloss of the scene's arm
    dofs, and the arm bodies carry gravcomp = 1 (the sim's stand-in for the robot adding
    gravity)."""
    m, kin = pair.m, pair.kin
    assert np.all(m.dof_armature[pair.dadr] > 0)  # otherwise the armature check below is vacuous
    np.testing.assert_allclose(kin.model.armature, m.dof_armature[pair.dadr], rtol=0, atol=1e-15)
    np.testing.assert_allclose(kin.model.damping, m.dof_damping[pair.dadr], rtol=0, atol=1e-15)
    np.testing.assert_allclose(kin.model.friction, m.dof_frictionloss[pair.dadr], rtol=0, atol=1e-15)
    moving = [m.body(name).id for name in ARM_BODIES]
    np.testing.assert_array_equal(m.body_gravcomp[moving], 1.0)


# -- kinematics -----------------------------------------------------------------------------


def test_fingertip_and_flange_pose_match_mujoco(pair: Pair) -> None:
    """Position and orientation of the fingertip (EE) and flange frames, from pose() and from
    compute().O_T_EE, equal MuJoCo's site_xpos / site_xmat to 1e-8 at 200 random states."""
    worst = {"pos": 0.0, "rot": 0.0}
    for q, dq, q_obj in _states(pair.m):
        pair.set_state(q, dq, q_obj)
        dyn = pair.kin.compute(q, dq)
        frames = ((EE_SITE, pair.kin.pose(q)), (EE_SITE, dyn.O_T_EE), (FLANGE_SITE, pair.kin.pose(q, FLANGE_SITE)))
        for site, T in frames:
            sid = pair.m.site(site).id
            worst["pos"] = max(worst["pos"], np.abs(T[:3, 3] - pair.d.site_xpos[sid]).max())
            worst["rot"] = max(worst["rot"], np.abs(T[:3, :3] - pair.d.site_xmat[sid].reshape(3, 3)).max())
    assert worst["pos"] < TOL, worst
    assert worst["rot"] < TOL, worst


def test_jacobian_matches_mj_jacSite(pair: Pair) -> None:
    """The 6x7 EE Jacobian (LOCAL_WORLD_ALIGNED: linear then angular, both in the base frame),
    from jacobian() and compute().J, equals MuJoCo's mj_jacSite (world frame) restricted to the
    arm's dof columns to 1e-8; MuJoCo's columns of the object's dofs are zero."""
    worst = 0.0
    for q, dq, q_obj in _states(pair.m):
        pair.set_state(q, dq, q_obj)
        J_mj = _site_jacobian(pair, EE_SITE)
        assert np.all(J_mj[:, pair.obj_dofs] == 0.0)
        for J in (pair.kin.jacobian(q), pair.kin.compute(q, dq).J):
            assert J.shape == (6, DOF)
            worst = max(worst, np.abs(J - J_mj[:, pair.dadr]).max())
    assert worst < TOL, worst


# -- dynamics -------------------------------------------------------------------------------


def test_mass_matrix_matches_mj_fullM(pair: Pair) -> None:
    """The 7x7 joint-space mass matrix with armature, from mass_matrix() and compute().M,
    equals the arm block of MuJoCo's mj_fullM to 1e-8, is symmetric, and MuJoCo's arm-object
    coupling block is zero (the object is a separate tree)."""
    worst = 0.0
    for q, dq, q_obj in _states(pair.m):
        pair.set_state(q, dq, q_obj)
        M_mj = _full_mass_matrix(pair)
        assert np.all(M_mj[np.ix_(pair.dadr, pair.obj_dofs)] == 0.0)
        for M in (pair.kin.mass_matrix(q), pair.kin.compute(q, dq).M):
            np.testing.assert_array_equal(M, M.T)
            worst = max(worst, np.abs(M - M_mj[np.ix_(pair.dadr, pair.dadr)]).max())
    assert worst < TOL, worst


def test_gravity_matches_bias_at_rest_and_gravcomp(pair: Pair) -> None:
    """g(q), from gravity() and compute().g, equals MuJoCo's qfrc_bias at zero velocity (bias
    holds gravity; gravcomp does not remove it from there) and equals qfrc_gravcomp, the
    passive force by which MuJoCo cancels it (gravcomp = 1 on every moving arm body), to 1e-8."""
    worst = {"bias": 0.0, "gravcomp": 0.0}
    for q, _dq, q_obj in _states(pair.m):
        pair.set_state(q, np.zeros(DOF), q_obj)
        bias = pair.d.qfrc_bias[pair.dadr]
        gravcomp = pair.d.qfrc_gravcomp[pair.dadr]
        for g in (pair.kin.gravity(q), pair.kin.compute(q, np.zeros(DOF)).g):
            worst["bias"] = max(worst["bias"], np.abs(g - bias).max())
            worst["gravcomp"] = max(worst["gravcomp"], np.abs(g - gravcomp).max())
    assert worst["bias"] < TOL, worst
    assert worst["gravcomp"] < TOL, worst


def test_coriolis_matches_bias_difference(pair: Pair) -> None:
    """c = C(q, dq) dq, from coriolis() and compute().c, equals MuJoCo's
    qfrc_bias(q, dq) - qfrc_bias(q, 0) to 1e-8 at random velocities within Franka's limits."""
    worst = 0.0
    largest = 0.0
    for q, dq, q_obj in _states(pair.m):
        pair.set_state(q, np.zeros(DOF), q_obj)
        bias_rest = pair.d.qfrc_bias[pair.dadr].copy()
        pair.set_state(q, dq, q_obj)
        c_mj = pair.d.qfrc_bias[pair.dadr] - bias_rest
        largest = max(largest, np.abs(c_mj).max())
        for c in (pair.kin.coriolis(q, dq), pair.kin.compute(q, dq).c):
            worst = max(worst, np.abs(c - c_mj).max())
    assert largest > 0.1  # the velocities are large enough for the check to mean something
    assert worst < TOL, worst


def test_dJ_dq_matches_finite_difference_and_mj_jacDot(pair: Pair) -> None:
    """compute().dJ_dq equals (J(q + h dq) - J(q - h dq)) / (2h) @ dq (central difference,
    h = 1e-6 s: truncation O(h^2) ~ 1e-11, round-off ~ eps |J| |dq|_1 / h ~ 1e-9, so the
    tolerance is 20x that round-off bound), and MuJoCo's mj_jacDot @ dq to 1e-8."""
    h = FD_STEP
    worst_fd = 0.0
    worst_mj = 0.0
    sid = pair.m.site(EE_SITE).id
    for q, dq, q_obj in _states(pair.m):
        pair.set_state(q, dq, q_obj)
        dJ_dq = pair.kin.compute(q, dq).dJ_dq
        J_plus, J_minus = pair.kin.jacobian(q + h * dq), pair.kin.jacobian(q - h * dq)
        fd = (J_plus - J_minus) / (2 * h) @ dq
        tol_fd = 20 * EPS * max(1.0, np.abs(J_plus).max()) * np.abs(dq).sum() / h + (h * np.abs(dq).max()) ** 2
        assert np.abs(dJ_dq - fd).max() < tol_fd, (np.abs(dJ_dq - fd).max(), tol_fd)
        worst_fd = max(worst_fd, np.abs(dJ_dq - fd).max())
        jacp = np.zeros((3, pair.m.nv))
        jacr = np.zeros((3, pair.m.nv))
        mujoco.mj_jacDot(pair.m, pair.d, jacp, jacr, pair.d.site_xpos[sid], pair.m.site_bodyid[sid])
        ref = np.concatenate((jacp[:, pair.dadr] @ dq, jacr[:, pair.dadr] @ dq))
        worst_mj = max(worst_mj, np.abs(dJ_dq - ref).max())
    assert worst_mj < TOL, worst_mj


def test_compute_results_do_not_alias_pinocchio_data(pair: Pair) -> None:
    """An ArmDynamics keeps its values when compute() is called again at another state (the
    controller holds last tick's terms while computing the next)."""
    states = list(_states(pair.m, n=2))
    first = pair.kin.compute(states[0][0], states[0][1])
    kept = {name: np.array(getattr(first, name), copy=True) for name in ("O_T_EE", "J", "dJ_dq", "M", "c", "g")}
    second = pair.kin.compute(states[1][0], states[1][1])
    for name, value in kept.items():
        np.testing.assert_array_equal(getattr(first, name), value, err_msg=name)
        assert not np.array_equal(getattr(second, name), value), name


# -- inverse kinematics ---------------------------------------------------------------------

R_DOWN = np.diag([1.0, -1.0, -1.0])  # finger pointing down, finger x along base x
CUBE_CENTRE_M = np.array([0.45, 0.0, 0.30])
CUBE_HALF_M = 0.10


@pytest.fixture(scope="module")
def arm(tmp_path_factory: pytest.TempPathFactory) -> tuple[ArmKinematics, mujoco.MjModel]:
    _, arm_path = export_scene("open_cap", tmp_path_factory.mktemp("ik"))
    return ArmKinematics(arm_path), mujoco.MjModel.from_xml_path(str(arm_path))


def _cube_targets(n_per_axis: int = 5) -> list[np.ndarray]:
    axis = np.linspace(-CUBE_HALF_M, CUBE_HALF_M, n_per_axis)
    return [CUBE_CENTRE_M + np.array(offset) for offset in itertools.product(axis, repeat=3)]


def _mujoco_site_pose(m: mujoco.MjModel, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = mujoco.MjData(m)
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    sid = m.site(EE_SITE).id
    return d.site_xpos[sid].copy(), d.site_xmat[sid].reshape(3, 3).copy()


@pytest.mark.parametrize("seed", ["default", "ready"])
def test_ik_round_trips_over_workspace_cube(arm: tuple[ArmKinematics, mujoco.MjModel], seed: str) -> None:
    """For 125 targets on a 5x5x5 grid over the 20 cm cube centred at (0.45, 0, 0.30) with the
    finger pointing down (R = diag(1, -1, -1)), inverse_kinematics (default seed, and seeded
    from Q_READY_RAD) returns q within the joint limits whose fingertip pose, by Pinocchio and
    by MuJoCo's own forward kinematics of arm.xml, equals the target to 1e-6."""
    kin, m = arm
    for target in _cube_targets():
        if seed == "default":
            q = kin.inverse_kinematics(target, R_DOWN)
        else:
            q = kin.inverse_kinematics(target, R_DOWN, Q_READY_RAD)
        assert np.all(q >= Q_MIN_RAD) and np.all(q <= Q_MAX_RAD), q
        T = kin.pose(q)
        np.testing.assert_allclose(T[:3, 3], target, rtol=0, atol=IK_TOL)
        np.testing.assert_allclose(T[:3, :3], R_DOWN, rtol=0, atol=IK_TOL)
        p_mj, R_mj = _mujoco_site_pose(m, q)
        np.testing.assert_allclose(p_mj, target, rtol=0, atol=IK_TOL)
        np.testing.assert_allclose(R_mj, R_DOWN, rtol=0, atol=IK_TOL)


def test_ik_from_singular_seed_still_converges(arm: tuple[ArmKinematics, mujoco.MjModel]) -> None:
    """Seeded at the stretched, singular arm (q = 0, elbow on its joint-4 limit), where plain
    damped least squares stalls against the limits, IK still reaches the cube's corners (it
    retries from the ready pose)."""
    kin, _ = arm
    for target in _cube_targets(n_per_axis=2):
        q = kin.inverse_kinematics(target, R_DOWN, np.zeros(DOF))
        T = kin.pose(q)
        np.testing.assert_allclose(T[:3, 3], target, rtol=0, atol=IK_TOL)
        np.testing.assert_allclose(T[:3, :3], R_DOWN, rtol=0, atol=IK_TOL)


def test_ik_unreachable_target_raises(arm: tuple[ArmKinematics, mujoco.MjModel]) -> None:
    """A target 2 m from the base (the arm reaches about 1 m) raises PbhwError, never returns
    a wrong q."""
    kin, _ = arm
    with pytest.raises(PbhwError, match="did not converge"):
        kin.inverse_kinematics(np.array([2.0, 0.0, 0.3]), R_DOWN, Q_READY_RAD)
