"""The task scenes (pbhw.sim.scene): what the exported files contain, and the task objects'
mechanics checked physically by simulating the exported scene.xml with plain MuJoCo.

Expected values come from Franka's limits (pbhw.franka_constants) and from what the task
objects are documented to do (sim/assets/objects/*.xml): a flip cap that snaps shut below its
over-centre angle and flips open to its stop above it, a bistable breaker rocker, a dial held
by friction.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import pytest

from pbhw.errors import ConfigError
from pbhw.franka_constants import (
    ACTUATOR_NAMES,
    DOF,
    FINGER_CAMERA,
    FINGER_LED,
    FIXED_CAMERA,
    JOINT_NAMES,
    Q_MAX_RAD,
    Q_MIN_RAD,
    Q_READY_RAD,
    TAU_MAX_NM,
)
from pbhw.sim.scene import TASK_OBJECTS, build_scene, build_scene_spec, export_scene
from pbhw.tasks import TASKS as CONFIG_TASKS

TASKS = ("open_cap", "turn_dial", "turn_breaker")
SEED = 7
HOLD_STILL_RAD = 1e-3


@dataclass
class Exported:
    task: str
    scene_path: Path
    arm_path: Path
    scene: mujoco.MjModel
    arm: mujoco.MjModel


@pytest.fixture(scope="module", params=TASKS)
def exported(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Exported:
    task = request.param
    scene_path, arm_path = export_scene(task, tmp_path_factory.mktemp(task))
    return Exported(
        task,
        scene_path,
        arm_path,
        mujoco.MjModel.from_xml_path(str(scene_path)),
        mujoco.MjModel.from_xml_path(str(arm_path)),
    )


def _hinge_names(m: mujoco.MjModel) -> list[str]:
    return [m.joint(j).name for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]


def _arm_qpos_adr(m: mujoco.MjModel) -> np.ndarray:
    return np.array([m.jnt_qposadr[m.joint(name).id] for name in JOINT_NAMES])


# -- file contents ----------------------------------------------------------------------------


def test_export_writes_loadable_files(exported: Exported) -> None:
    """export_scene writes scene.xml and arm.xml that plain MjModel.from_xml_path loads; the
    scene holds the arm (7 dofs) plus its task's object joint, the arm file the arm alone."""
    assert exported.scene_path.name == "scene.xml" and exported.scene_path.is_file()
    assert exported.arm_path.name == "arm.xml" and exported.arm_path.is_file()
    assert exported.arm.nv == DOF
    obj_joint = TASK_OBJECTS[exported.task].joint
    assert exported.scene.joint(obj_joint).type == mujoco.mjtJoint.mjJNT_HINGE
    assert exported.scene.nv == DOF + 1
    assert mujoco.mj_name2id(exported.arm, mujoco.mjtObj.mjOBJ_JOINT, obj_joint) == -1


# What must survive the round trip through scene.xml, per named element (element order may
# differ between the composed spec and the file, so elements are matched by name).
_ROUND_TRIP_FIELDS = {
    mujoco.mjtObj.mjOBJ_BODY: ("body", ("mass", "inertia", "ipos", "iquat", "pos", "quat", "gravcomp")),
    mujoco.mjtObj.mjOBJ_JOINT: ("jnt", ("type", "range", "limited", "axis", "pos", "stiffness")),
    mujoco.mjtObj.mjOBJ_SITE: ("site", ("pos", "quat")),
    mujoco.mjtObj.mjOBJ_ACTUATOR: ("actuator", ("ctrlrange", "ctrllimited", "gear", "gainprm", "biasprm")),
    mujoco.mjtObj.mjOBJ_CAMERA: ("cam", ("pos", "quat", "fovy")),
    mujoco.mjtObj.mjOBJ_TENDON: ("tendon", ("stiffness", "lengthspring", "damping")),
}
_DOF_FIELDS = ("armature", "damping", "frictionloss", "solref", "solimp")


def _by_name(m: mujoco.MjModel, kind: mujoco.mjtObj, prefix: str, attr: str) -> dict[str, np.ndarray]:
    count = {"body": m.nbody, "jnt": m.njnt, "site": m.nsite, "actuator": m.nu, "cam": m.ncam, "tendon": m.ntendon}
    values = getattr(m, f"{prefix}_{attr}")
    return {mujoco.mj_id2name(m, kind, i): np.asarray(values[i]) for i in range(count[prefix])}


def test_exported_scene_equals_built_scene(exported: Exported) -> None:
    """scene.xml compiles to the same model as build_scene(task), which the simulator runs:
    for every named body, joint (and its dof), site, actuator, camera and tendon, the same
    masses, inertias, placements, limits, joint and actuator parameters, to 1e-12 relative
    (writing the file must not round the model), and the same physics options."""
    built, loaded = build_scene(exported.task), exported.scene
    for kind, (prefix, attrs) in _ROUND_TRIP_FIELDS.items():
        for attr in attrs:
            want, got = _by_name(built, kind, prefix, attr), _by_name(loaded, kind, prefix, attr)
            assert sorted(got) == sorted(want), (prefix, attr)
            for name, value in want.items():
                np.testing.assert_allclose(got[name], value, rtol=1e-12, atol=1e-15, err_msg=f"{prefix} {name} {attr}")
    for name in _by_name(built, mujoco.mjtObj.mjOBJ_JOINT, "jnt", "type"):
        dof_b, dof_l = built.jnt_dofadr[built.joint(name).id], loaded.jnt_dofadr[loaded.joint(name).id]
        for attr in _DOF_FIELDS:
            np.testing.assert_allclose(
                getattr(loaded, f"dof_{attr}")[dof_l],
                getattr(built, f"dof_{attr}")[dof_b],
                rtol=1e-12,
                atol=1e-15,
                err_msg=f"dof of {name} {attr}",
            )
    for attr in ("timestep", "gravity", "integrator", "cone", "impratio"):
        np.testing.assert_array_equal(getattr(loaded.opt, attr), getattr(built.opt, attr), err_msg=attr)


@pytest.mark.parametrize("which", ["arm", "scene"])
def test_ready_keyframe_is_franka_ready_pose(exported: Exported, which: str) -> None:
    """The "ready" keyframe of each file puts joint1..joint7 at Franka's ready pose
    (Q_READY_RAD; the MJCF writes it to 6 decimals) and every other joint at its qpos0."""
    m = getattr(exported, which)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("ready").id)
    qadr = _arm_qpos_adr(m)
    np.testing.assert_allclose(d.qpos[qadr], Q_READY_RAD, rtol=0, atol=1e-6)
    others = np.setdiff1d(np.arange(m.nq), qadr)
    np.testing.assert_array_equal(d.qpos[others], m.qpos0[others])


@pytest.mark.parametrize("which", ["arm", "scene"])
def test_arm_joints_are_franka_hinges(exported: Exported, which: str) -> None:
    """arm.xml has exactly 7 hinge joints, joint1..joint7; scene.xml has those plus the task
    object's joint and nothing else; all arm joints are limited to Franka's range."""
    m = getattr(exported, which)
    obj_joint = TASK_OBJECTS[exported.task].joint
    expected = set(JOINT_NAMES) | ({obj_joint} if which == "scene" else set())
    assert m.njnt == len(expected)
    assert sorted(_hinge_names(m)) == sorted(expected)
    ids = [m.joint(name).id for name in JOINT_NAMES]
    assert m.jnt_limited[ids].all()
    np.testing.assert_allclose(m.jnt_range[ids, 0], Q_MIN_RAD, rtol=0, atol=1e-12)
    np.testing.assert_allclose(m.jnt_range[ids, 1], Q_MAX_RAD, rtol=0, atol=1e-12)


@pytest.mark.parametrize("which", ["arm", "scene"])
def test_actuators_are_plain_torque_motors(exported: Exported, which: str) -> None:
    """7 actuators, one per joint in order, each a plain motor (joint transmission, gear 1,
    fixed gain 1, no bias, no activation dynamics), ctrllimited to ±87 Nm (joints 1-4) and
    ±12 Nm (5-7); and physically: ctrl u on actuator i puts exactly u Nm on joint i alone."""
    m = getattr(exported, which)
    np.testing.assert_array_equal(TAU_MAX_NM, [87.0] * 4 + [12.0] * 3)  # Franka's datasheet
    assert m.nu == DOF
    for i, (act, joint) in enumerate(zip(ACTUATOR_NAMES, JOINT_NAMES, strict=True)):
        a = m.actuator(act).id
        assert a == i
        assert m.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT
        assert m.actuator_trnid[a, 0] == m.joint(joint).id
        np.testing.assert_array_equal(m.actuator_gear[a], [1, 0, 0, 0, 0, 0])
        assert m.actuator_dyntype[a] == mujoco.mjtDyn.mjDYN_NONE
        assert m.actuator_gaintype[a] == mujoco.mjtGain.mjGAIN_FIXED
        assert m.actuator_gainprm[a, 0] == 1.0 and not np.any(m.actuator_gainprm[a, 1:])
        assert m.actuator_biastype[a] == mujoco.mjtBias.mjBIAS_NONE
        assert not np.any(m.actuator_biasprm[a])
        assert m.actuator_ctrllimited[a]
        np.testing.assert_array_equal(m.actuator_ctrlrange[a], [-TAU_MAX_NM[i], TAU_MAX_NM[i]])

    d = mujoco.MjData(m)
    d.qpos[_arm_qpos_adr(m)] = Q_READY_RAD
    dofs = np.array([m.jnt_dofadr[m.joint(name).id] for name in JOINT_NAMES])
    rng = np.random.default_rng(SEED)
    u = rng.uniform(-TAU_MAX_NM, TAU_MAX_NM)
    d.ctrl[:] = u
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.qfrc_actuator[dofs], u, rtol=0, atol=1e-12)
    assert not np.any(np.delete(d.qfrc_actuator, dofs))
    # Beyond the range the command is clamped, as the robot would refuse it.
    d.ctrl[:] = 2 * TAU_MAX_NM
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.qfrc_actuator[dofs], TAU_MAX_NM, rtol=0, atol=1e-12)


@pytest.mark.parametrize("which", ["arm", "scene"])
def test_cameras_and_led(exported: Exported, which: str) -> None:
    """The finger camera and the finger LED ride on the finger body (in both files); the fixed
    camera is in scene.xml, fixed to the world, and not part of the arm file."""
    m = getattr(exported, which)
    finger = m.body("finger").id
    assert m.cam_bodyid[m.camera(FINGER_CAMERA).id] == finger
    assert m.light_bodyid[m.light(FINGER_LED).id] == finger
    fixed = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, FIXED_CAMERA)
    if which == "scene":
        assert fixed >= 0 and m.cam_bodyid[fixed] == 0
    else:
        assert fixed == -1


def test_unknown_task_raises_config_error(tmp_path: Path) -> None:
    """An unknown task raises ConfigError on field "task" whose message lists every valid task,
    from build_scene_spec, build_scene and export_scene alike (which then writes no scene)."""
    assert set(CONFIG_TASKS) == set(TASKS) == set(TASK_OBJECTS)
    for build in (build_scene_spec, build_scene, lambda t: export_scene(t, tmp_path)):
        with pytest.raises(ConfigError) as info:
            build("open_door")
        assert info.value.field == "task"
        message = str(info.value)
        assert "task" in message and "open_door" in message
        for task in TASKS:
            assert task in message
    assert not (tmp_path / "scene.xml").exists()


# -- the whole scene at rest --------------------------------------------------------------------


def _collision_free_poses(m: mujoco.MjModel, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Q_READY_RAD and n random arm poses within the limits that touch nothing."""
    d = mujoco.MjData(m)
    qadr = _arm_qpos_adr(m)
    poses = [Q_READY_RAD.copy()]
    while len(poses) < n + 1:
        q = rng.uniform(Q_MIN_RAD + 0.05, Q_MAX_RAD - 0.05)
        mujoco.mj_resetData(m, d)
        d.qpos[qadr] = q
        mujoco.mj_forward(m, d)
        if d.ncon == 0:
            poses.append(q)
    return poses


def test_zero_torque_arm_holds_still(exported: Exported) -> None:
    """With zero commanded torque the scene steps 1000 times (1 s) without NaNs or MuJoCo
    warnings and the arm stays within 1e-3 rad of where it started (gravity compensation
    holds it, as the real robot does), at the ready pose and at 3 random contact-free poses."""
    m = exported.scene
    d = mujoco.MjData(m)
    qadr = _arm_qpos_adr(m)
    for q0 in _collision_free_poses(m, 3, np.random.default_rng(SEED)):
        mujoco.mj_resetData(m, d)
        d.qpos[qadr] = q0
        mujoco.mj_forward(m, d)
        drift = 0.0
        for _ in range(1000):
            d.ctrl[:] = 0.0
            mujoco.mj_step(m, d)
            drift = max(drift, np.abs(d.qpos[qadr] - q0).max())
        assert np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all() and np.isfinite(d.qacc).all()
        assert all(w.number == 0 for w in d.warning), [w.number for w in d.warning]
        assert drift < HOLD_STILL_RAD, (q0, drift)


# -- task object mechanics -------------------------------------------------------------------


class ObjectSim:
    """The exported scene of one task, arm parked at the ready pose, the object joint free."""

    def __init__(self, exported: Exported, joint: str) -> None:
        self.m = exported.scene
        self.d = mujoco.MjData(self.m)
        jid = self.m.joint(joint).id
        self.qadr = int(self.m.jnt_qposadr[jid])
        self.dadr = int(self.m.jnt_dofadr[jid])
        self.lo, self.hi = (float(x) for x in self.m.jnt_range[jid])
        self.friction = float(self.m.dof_frictionloss[self.dadr])

    def release(self, angle: float) -> None:
        mujoco.mj_resetData(self.m, self.d)
        self.d.qpos[_arm_qpos_adr(self.m)] = Q_READY_RAD
        self.d.qpos[self.qadr] = angle
        mujoco.mj_forward(self.m, self.d)

    def run(self, seconds: float, torque_nm: float = 0.0) -> np.ndarray:
        """Step for ``seconds`` with ``torque_nm`` on the object joint; the joint's trajectory."""
        out = np.empty(round(seconds / self.m.opt.timestep))
        for k in range(out.size):
            self.d.qfrc_applied[self.dadr] = torque_nm
            mujoco.mj_step(self.m, self.d)
            out[k] = self.d.qpos[self.qadr]
        return out

    def gravity_torque(self, angle: float) -> float:
        """Gravity torque on the object joint at ``angle`` (qfrc_bias at rest, no spring)."""
        self.release(angle)
        return float(self.d.qfrc_bias[self.dadr])


@pytest.fixture(scope="module")
def scenes(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Exported]:
    out = {}
    for task in TASKS:
        scene_path, arm_path = export_scene(task, tmp_path_factory.mktemp(f"mech_{task}"))
        out[task] = Exported(
            task,
            scene_path,
            arm_path,
            mujoco.MjModel.from_xml_path(str(scene_path)),
            mujoco.MjModel.from_xml_path(str(arm_path)),
        )
    return out


def test_cap_snaps_shut_below_over_centre(scenes: dict[str, Exported]) -> None:
    """The flip-cap lid released at 30 deg (below its over-centre angle) snaps shut: ≤ 2 deg
    within 1 s, and stays shut for 2 s more."""
    sim = ObjectSim(scenes["open_cap"], TASK_OBJECTS["open_cap"].joint)
    sim.release(np.deg2rad(30.0))
    sim.run(1.0)
    held = np.rad2deg(sim.run(2.0))
    assert held.max() <= 2.0, held.max()


def test_cap_flips_open_to_stop_above_over_centre(scenes: dict[str, Exported]) -> None:
    """The lid released at 70 deg (past over-centre) flips open to its stop (≥ 140 deg, within
    1 deg of the joint's upper limit) within 1 s, and stays there for 2 s."""
    sim = ObjectSim(scenes["open_cap"], TASK_OBJECTS["open_cap"].joint)
    sim.release(np.deg2rad(70.0))
    sim.run(1.0)
    held = np.rad2deg(sim.run(2.0))
    assert held.min() >= 140.0, held.min()
    assert np.abs(held - np.rad2deg(sim.hi)).max() < 1.0


@pytest.mark.parametrize("side", [-1.0, 1.0])
def test_breaker_is_bistable(scenes: dict[str, Exported], side: float) -> None:
    """The breaker rocker released 1 deg to either side of centre goes to that side's stop
    (within 1 deg of the joint limit) within 0.5 s and stays there for 2 s."""
    sim = ObjectSim(scenes["turn_breaker"], TASK_OBJECTS["turn_breaker"].joint)
    assert sim.lo < 0.0 < sim.hi
    stop = sim.hi if side > 0 else sim.lo
    sim.release(side * np.deg2rad(1.0))
    sim.run(0.5)
    held = sim.run(2.0)
    assert np.abs(held - stop).max() < np.deg2rad(1.0), (np.rad2deg(held[-1]), np.rad2deg(stop))


DIAL_ANGLES_RAD = (0.5, 2.0, 3.5)


def test_dial_friction_exceeds_its_gravity_torque(scenes: dict[str, Exported]) -> None:
    """The dial's friction (dof_frictionloss) is larger than the gravity torque of its
    off-centre fin at any angle, with margin, so friction can hold it (precondition of the
    holding tests below) and the fin's weight is not negligible (else they prove nothing)."""
    sim = ObjectSim(scenes["turn_dial"], TASK_OBJECTS["turn_dial"].joint)
    grav = [abs(sim.gravity_torque(a)) for a in np.linspace(sim.lo, sim.hi, 25)]
    assert 0.0 < max(grav) < 0.5 * sim.friction, (max(grav), sim.friction)
    assert max(grav) > 1e-3 * sim.friction


@pytest.mark.parametrize("angle", DIAL_ANGLES_RAD)
def test_dial_stays_where_left(scenes: dict[str, Exported], angle: float) -> None:
    """The dial left at an angle stays there for 2 s (≤ 1e-3 rad drift) against the gravity
    torque of its fin: friction holds it, so the potentiometer reading is the robot's doing."""
    sim = ObjectSim(scenes["turn_dial"], TASK_OBJECTS["turn_dial"].joint)
    sim.release(angle)
    traj = sim.run(2.0)
    assert np.abs(traj - angle).max() < HOLD_STILL_RAD, np.abs(traj - angle).max()


@pytest.mark.parametrize("direction", [-1.0, 1.0])
def test_dial_turns_only_above_its_friction(scenes: dict[str, Exported], direction: float) -> None:
    """A torque of half the dial's friction leaves it in place (≤ 1e-3 rad in 1 s); twice its
    friction turns it, in the torque's direction, by more than 0.2 rad within 1 s."""
    sim = ObjectSim(scenes["turn_dial"], TASK_OBJECTS["turn_dial"].joint)
    assert sim.friction > 0.0
    start = 0.5 * (sim.lo + sim.hi)
    sim.release(start)
    below = sim.run(1.0, direction * 0.5 * sim.friction)
    assert np.abs(below - start).max() < HOLD_STILL_RAD, np.abs(below - start).max()
    sim.release(start)
    above = sim.run(1.0, direction * 2.0 * sim.friction)
    assert direction * (above[-1] - start) > 0.2, above[-1] - start
