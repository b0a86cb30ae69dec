"""The real Franka driver against test doubles of its vendor bindings.

``FakePylibfranka`` and ``FakePandaLibfranka`` are TEST DOUBLES of pylibfranka (libfranka >= 0.10)
and of panda-python's libfranka 0.9.2 binding: the same class and method names, libfranka's
documented layouts (``O_T_EE`` column-major with the translation at 12..14, ``time`` a Duration,
errors named as ``franka::Errors`` spells them), and the robot's refusals: a torque change above
1 Nm per tick or a torque beyond the joint limit raises libfranka's ControlException naming
``controller_torque_discontinuity`` / ``tau_J_range_violation``, an injected contact raises
``cartesian_reflex``, and a robot in Reflex mode rejects a new motion until
``automatic_error_recovery()``. Where the real packages are installed, their API is checked
for every name the driver and these doubles use.
"""

from __future__ import annotations

import math
import sys
import threading
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from pbhw.drivers import franka_arm as fa
from pbhw.drivers import franka_backends as fb
from pbhw.drivers import libfranka_errors as fe
from pbhw.drivers import libfranka_state as fs
from pbhw.errors import (
    ArmError,
    CommunicationError,
    DeviceDisconnectedError,
    DeviceError,
    InvalidCommandError,
    JointLimitError,
    JointVelocityError,
    ReflexError,
    TorqueDiscontinuityError,
    TorqueLimitError,
)
from pbhw.franka_constants import TAU_MAX_NM
from pbhw.rig_config import ArmConfig, BenchArmConfig
from pbhw.samples import RobotMode

GRAVITY_NM = np.array([0.0, -20.0, 0.0, 15.0, 0.5, 2.0, 0.0])
F_T_EE_MODEL = np.array([[0.7071068, -0.7071068, 0, 0], [0.7071068, 0.7071068, 0, 0], [0, 0, 1, 0.1534], [0, 0, 0, 1]])
O_T_FLANGE = np.array([[1.0, 0, 0, 0.30], [0, -1.0, 0, 0.0], [0, 0, -1.0, 0.59], [0, 0, 0, 1]])


# -- test doubles of the bindings -------------------------------------------------------------
class Duration:
    def __init__(self, s: float) -> None:
        self._s = s

    def to_sec(self) -> float:
        return self._s


class Mode:
    def __init__(self, name: str) -> None:
        self.name = name


class Errors:
    """franka::Errors: one bool per name (pylibfranka spells tau_J_range_violation in lower case)."""

    def __init__(self, *names: str) -> None:
        for n in fe.FRANKA_ERROR_NAMES:
            setattr(self, n.lower(), n in names)
        self._names = names

    def __bool__(self) -> bool:
        return bool(self._names)

    def __str__(self) -> str:
        return "[" + ", ".join(f'"{n}"' for n in self._names) + "]"


class ControlException(RuntimeError):  # noqa: N818 - libfranka's name
    pass


class NetworkException(RuntimeError):  # noqa: N818
    pass


class CommandException(RuntimeError):  # noqa: N818
    pass


def reflex_message(name: str) -> str:
    return f'libfranka: Move command aborted: motion aborted by reflex! ["{name}"]\ncontrol_command_success_rate: 0.99'


class SimRobot:
    """The robot behind both doubles: its state, its checks, what it was sent."""

    def __init__(self) -> None:
        self.time_s = 4711.25
        self.q = np.array([0.0, -0.7854, 0.0, -2.3562, 0.0, 1.5708, 0.7854])
        self.tau_cmd = np.zeros(7)
        self.mode = "Idle"
        self.errors: tuple[str, ...] = ()
        self.F_T_NE = np.eye(4)
        self.NE_T_EE = np.eye(4)
        self.sent: list[np.ndarray] = []
        self.settings: dict[str, Any] = {}
        self.pending_reflex = False
        self.recoveries = 0

    def state(self) -> SimpleNamespace:
        F_T_EE = self.F_T_NE @ self.NE_T_EE
        O_T_EE = O_T_FLANGE @ F_T_EE
        return SimpleNamespace(
            time=Duration(self.time_s),
            q=list(self.q),
            dq=[0.0] * 7,
            tau_J=list(self.tau_cmd + GRAVITY_NM),
            tau_J_d=list(self.tau_cmd),
            tau_ext_hat_filtered=[0.1] * 7,
            O_T_EE=list(O_T_EE.flatten(order="F")),
            F_T_NE=list(self.F_T_NE.flatten(order="F")),
            F_T_EE=list(F_T_EE.flatten(order="F")),
            robot_mode=Mode(self.mode),
            current_errors=Errors(*self.errors) if self.mode == "Reflex" else Errors(),
            last_motion_errors=Errors(*self.errors),
        )

    def start(self) -> None:
        if self.mode == "Reflex":
            raise CommandException(
                'libfranka: Move command rejected: command not possible in the current mode ("Reflex")!'
            )
        self.mode = "Move"
        self.tau_cmd = np.zeros(7)

    def tick(self) -> SimpleNamespace:
        if self.mode != "Move":
            raise ControlException("libfranka: no motion running")
        self.time_s += 0.001
        if self.pending_reflex:
            self.pending_reflex = False
            self.abort("cartesian_reflex")
        return self.state()

    def command(self, tau: list[float]) -> None:
        if self.mode != "Move":
            raise ControlException("libfranka: no motion running")
        t = np.array(tau)
        if np.abs(t - self.tau_cmd).max() > 1.0 + 1e-9:
            self.abort("controller_torque_discontinuity")
        if (np.abs(t) > TAU_MAX_NM).any():
            self.abort("tau_J_range_violation")
        self.sent.append(t)
        self.tau_cmd = t

    def abort(self, name: str) -> None:
        self.mode, self.errors, self.tau_cmd = "Reflex", (name,), np.zeros(7)
        raise ControlException(reflex_message(name))

    def recover(self) -> None:
        self.recoveries += 1
        self.mode, self.errors = "Idle", ()


class FakeRobotConnection:
    """What both doubles' ``Robot`` share: the state and the settings, on ``self.sim``."""

    sim: SimRobot

    def read_once(self) -> SimpleNamespace:
        return self.sim.state()

    def set_collision_behavior(self, lt: list, ut: list, lf: list, uf: list) -> None:
        self.sim.settings["collision"] = (list(lt), list(ut), list(lf), list(uf))

    def set_load(self, m: float, com: list, inertia: list) -> None:
        self.sim.settings["load"] = (m, list(com), list(inertia))

    def _set_ee(self, NE_T_EE: list) -> None:
        self.sim.NE_T_EE = np.array(NE_T_EE).reshape(4, 4, order="F")

    def automatic_error_recovery(self) -> None:
        self.sim.recover()


class FakePylibfranka:
    """Test double of the ``pylibfranka`` module (see the module docstring)."""

    RealtimeConfig = SimpleNamespace(kEnforce="kEnforce", kIgnore="kIgnore")
    ControlException = ControlException
    NetworkException = NetworkException
    refused = ("10.0.0.99",)

    def __init__(self) -> None:
        self.robot = SimRobot()
        fake = self

        class Torques:
            def __init__(self, tau_J: list[float]) -> None:
                if len(tau_J) != 7:
                    raise TypeError("Torques needs 7 values")
                self.tau_J = list(tau_J)

        class ActiveControl:
            def readOnce(self) -> tuple[SimpleNamespace, Duration]:
                return fake.robot.tick(), Duration(0.001)

            def writeOnce(self, cmd: Torques) -> None:
                fake.robot.command(cmd.tau_J)

        class Robot(FakeRobotConnection):
            sim = fake.robot
            set_EE = FakeRobotConnection._set_ee

            def __init__(self, ip: str, realtime: str) -> None:
                if ip in FakePylibfranka.refused:
                    raise NetworkException("libfranka: Connection to FCI refused. Please enable FCI mode in Desk.")
                fake.robot.settings["realtime"] = realtime

            def start_torque_control(self) -> ActiveControl:
                fake.robot.start()
                return ActiveControl()

            def stop(self) -> None:
                if fake.robot.mode == "Move":
                    fake.robot.mode = "Idle"

        self.Torques = Torques
        self.Robot = Robot


class FakePandaLibfranka:
    """Test double of panda-python's ``libfranka`` (0.9.2): the torque loop is a callback run
    by ``Robot.control(callback, limit_rate, cutoff_frequency)`` until ``motion_finished``; every
    failure is a RuntimeError carrying libfranka's text."""

    RealtimeConfig = SimpleNamespace(kEnforce="kEnforce", kIgnore="kIgnore")

    def __init__(self) -> None:
        self.robot = SimRobot()
        self.control_args: tuple[bool, float] | None = None
        fake = self

        class Torques:
            def __init__(self, torques: list[float]) -> None:
                self.tau_J = list(torques)
                self.motion_finished = False

        class Robot(FakeRobotConnection):
            sim = fake.robot
            set_ee = FakeRobotConnection._set_ee

            def __init__(self, ip: str, realtime: str) -> None:
                pass

            def control(self, callback: Any, limit_rate: bool = True, cutoff_frequency: float = 100.0) -> None:
                fake.control_args = (limit_rate, cutoff_frequency)
                try:
                    fake.robot.start()
                    period = 0.0
                    for _ in range(100_000):
                        torques = callback(fake.robot.tick(), Duration(period))
                        period = 0.001
                        fake.robot.command(torques.tau_J)
                        if torques.motion_finished:
                            fake.robot.mode = "Idle"
                            return
                except (ControlException, CommandException) as exc:
                    raise RuntimeError(str(exc)) from None

            def stop(self) -> None:
                pass

        self.Torques = Torques
        self.Robot = Robot


# -- fixtures ---------------------------------------------------------------------------------
BENCH = BenchArmConfig(robot_ip="172.16.0.2", realtime=False, load_mass_kg=0.12, load_com_m=(0.0, 0.0, 0.05))


def fr3_arm() -> tuple[fa.FrankaArm, FakePylibfranka]:
    fake = FakePylibfranka()
    backend = fb.PylibfrankaBackend(BENCH.robot_ip, realtime=False, module=fake)
    return fa.FrankaArm(ArmConfig(), BENCH, F_T_EE=F_T_EE_MODEL, backend=backend), fake


def ramp(arm: fa.FrankaArm, target: np.ndarray, ticks: int) -> None:
    for k in range(1, ticks + 1):
        arm.read_state()
        arm.write_torque(target * k / ticks)


# -- layouts and error names ------------------------------------------------------------------
def test_column_major_transform_matches_libfranka_layout() -> None:
    # libfranka: O_T_EE is column-major; elements 12, 13, 14 are the position. A rotation of
    # +90 deg about z has first column (0, 1, 0) and second column (-1, 0, 0).
    values = [0, 1, 0, 0, -1, 0, 0, 0, 0, 0, 1, 0, 0.4, -0.1, 0.55, 1]
    T = fs.matrix_from_column_major(values)
    np.testing.assert_array_equal(T[:3, 3], [0.4, -0.1, 0.55])
    np.testing.assert_array_equal(T[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    assert fs.column_major_from_matrix(T) == [float(v) for v in values]
    with pytest.raises(DeviceError, match="16-value"):
        fs.matrix_from_column_major(values[:12])


def test_state_conversion_units_time_and_modes() -> None:
    robot = SimRobot()
    robot.tau_cmd = np.full(7, 0.5)
    s = fs.robot_state_from_libfranka(robot.state(), host_time=12.0)
    assert s.time == pytest.approx(4711.25) and s.host_time == 12.0
    np.testing.assert_allclose(s.q, robot.q)
    np.testing.assert_allclose(s.tau_J, 0.5 + GRAVITY_NM)  # measured torque includes gravity
    np.testing.assert_allclose(s.tau_J_d, 0.5)  # the command excludes it
    np.testing.assert_allclose(s.O_T_EE, O_T_FLANGE)
    assert s.robot_mode == RobotMode.IDLE and s.last_error == ""
    robot.mode, robot.errors = "Reflex", ("joint_reflex",)
    s = fs.robot_state_from_libfranka(robot.state(), host_time=12.0)
    assert s.robot_mode == RobotMode.REFLEX and s.last_error == "joint_reflex"
    robot.mode = "Move"
    assert fs.robot_state_from_libfranka(robot.state(), 0.0).robot_mode == RobotMode.MOVE


@pytest.mark.parametrize(
    ("name", "cls"),
    [
        ("controller_torque_discontinuity", TorqueDiscontinuityError),
        ("tau_J_range_violation", TorqueLimitError),
        ("joint_position_limits_violation", JointLimitError),
        ("joint_velocity_violation", JointVelocityError),
        ("cartesian_reflex", ReflexError),
        ("joint_reflex", ReflexError),
        ("communication_constraints_violation", CommunicationError),
        ("power_limit_violation", ArmError),
    ],
)
def test_libfranka_errors_map_by_name(name: str, cls: type[ArmError]) -> None:
    for exc in (ControlException(reflex_message(name)), RuntimeError(reflex_message(name))):  # pylibfranka, panda-py
        err = fe.device_error_from_libfranka(exc, "172.16.0.2")
        assert type(err) is cls and err.franka_error == name
        assert "172.16.0.2" in str(err) and name in str(err)
    assert fe.franka_error_names(Errors(name)) == (name,)
    assert fe.franka_error_names(str(Errors(name, "joint_reflex"))) == tuple(dict.fromkeys((name, "joint_reflex")))


def test_network_version_and_realtime_failures_say_what_to_do() -> None:
    err = fe.device_error_from_libfranka(NetworkException("libfranka: Connection error: Host not found"), "10.1.2.3")
    assert isinstance(err, DeviceDisconnectedError) and "10.1.2.3" in str(err) and "FCI" in str(err)
    err = fe.device_error_from_libfranka(
        RuntimeError("libfranka: Incompatible library version (server version: 5, library version: 9)"), "h"
    )
    assert "panda-python" in str(err)
    err = fe.device_error_from_libfranka(RuntimeError("libfranka: unable to set realtime scheduling"), "h")
    assert "realtime = false" in str(err)


def test_missing_vendor_package_names_the_pip_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pylibfranka", None)  # import fails as if not installed
    with pytest.raises(DeviceError, match=r"pip install 'pbhw\[bench-fr3\]'"):
        fb.import_vendor("pylibfranka")
    monkeypatch.setitem(sys.modules, "panda_py", None)
    with pytest.raises(DeviceError, match=r"pip install 'pbhw\[bench-panda\]'"):
        fb.PandaPyBackend("172.16.0.2")


# -- the double itself refuses what the robot refuses ------------------------------------------
def test_double_refuses_a_torque_jump_as_libfranka_does() -> None:
    fake = FakePylibfranka()
    ctl = fake.Robot("172.16.0.2", "kIgnore").start_torque_control()
    ctl.readOnce()
    ctl.writeOnce(fake.Torques([1.0] + [0.0] * 6))
    with pytest.raises(ControlException, match="controller_torque_discontinuity") as info:
        ctl.writeOnce(fake.Torques([2.5] + [0.0] * 6))
    err = fe.device_error_from_libfranka(info.value, "172.16.0.2")
    assert isinstance(err, TorqueDiscontinuityError)
    with pytest.raises(CommandException, match="Reflex"):
        fake.Robot("172.16.0.2", "kIgnore").start_torque_control()


# -- the arm over pylibfranka -----------------------------------------------------------------
def test_connect_sets_thresholds_load_and_end_effector() -> None:
    arm, fake = fr3_arm()
    fake.robot.F_T_NE = np.array([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.1034], [0, 0, 0, 1]])  # Desk's gripper
    with arm:
        lt, ut, lf, uf = fake.robot.settings["collision"]
        assert lf == uf
        assert lt == ut == list(ArmConfig().collision_torque_threshold_Nm)
        assert lf[:3] == [ArmConfig().collision_force_threshold_N] * 3
        assert lf[3:] == [BENCH.collision_moment_threshold_Nm] * 3
        assert fake.robot.settings["load"] == (0.12, [0.0, 0.0, 0.05], [0.0] * 9)
        np.testing.assert_allclose(fake.robot.F_T_NE @ fake.robot.NE_T_EE, F_T_EE_MODEL, atol=1e-12)
        np.testing.assert_allclose(arm.read_state().O_T_EE, O_T_FLANGE @ F_T_EE_MODEL, atol=1e-12)
        assert fake.robot.settings["realtime"] == "kIgnore"


def test_torque_loop_echoes_commands_at_robot_time() -> None:
    arm, fake = fr3_arm()
    with arm:
        target = np.array([3.0, -2.0, 1.0, 0.5, 0.2, -0.1, 0.05])
        ramp(arm, target, 5)
        s = arm.read_state()
        np.testing.assert_allclose(s.tau_J_d, target)  # the previous command, as applied
        np.testing.assert_allclose(s.tau_J, target + GRAVITY_NM)  # gravity added by the robot
        assert s.time == pytest.approx(4711.25 + 0.006) and s.robot_mode == RobotMode.MOVE
        assert len(fake.robot.sent) == 5
        assert arm.health().ok and arm.health().counters["ticks"] == 6


def test_jump_is_refused_before_sending_and_holds_until_recover() -> None:
    arm, fake = fr3_arm()
    with arm:
        ramp(arm, np.full(7, 0.8), 1)
        arm.read_state()
        sent = len(fake.robot.sent)
        with pytest.raises(TorqueDiscontinuityError, match=r"joint 1 torque jumped 4\.200 Nm") as info:
            arm.write_torque(np.full(7, 5.0))
        assert info.value.franka_error == "controller_torque_discontinuity"
        assert len(fake.robot.sent) == sent and fake.robot.mode == "Idle"  # never reached the robot
        with pytest.raises(TorqueDiscontinuityError, match="recover"):
            arm.write_torque(np.zeros(7))
        s = arm.read_state()
        assert s.robot_mode == RobotMode.REFLEX and s.last_error == "controller_torque_discontinuity"
        assert not arm.health().ok
        arm.recover()
        assert fake.robot.recoveries == 1
        s = arm.read_state()
        assert s.robot_mode == RobotMode.MOVE
        np.testing.assert_array_equal(s.tau_J_d, 0.0)  # the loop restarts from zero
        with pytest.raises(TorqueDiscontinuityError):
            arm.write_torque(np.full(7, 1.5))


def test_torque_limit_and_invalid_commands() -> None:
    arm, fake = fr3_arm()
    with arm:
        arm.write_torque(np.zeros(7))  # before the loop runs: zero is accepted, nothing is sent
        with pytest.raises(InvalidCommandError, match="first read_state"):
            arm.write_torque(np.full(7, 0.5))
        arm.read_state()
        with pytest.raises(InvalidCommandError, match="NaN"):
            arm.write_torque([math.nan] + [0.0] * 6)
        with pytest.raises(InvalidCommandError, match="shape"):
            arm.write_torque(np.zeros(6))
        assert fake.robot.sent == [] and arm.error is None  # rejected, never sent, still running
        arm.write_torque(np.zeros(7))
        fake.robot.tau_cmd = np.zeros(7)
        for k in range(1, 14):
            arm.read_state()
            arm.write_torque(np.r_[0.0, 0.0, 0.0, 0.0, min(k, 12.0), 0.0, 0.0])
        arm.read_state()
        with pytest.raises(TorqueLimitError, match=r"joint 5 torque 13\.00 Nm"):
            arm.write_torque(np.r_[0.0, 0.0, 0.0, 0.0, 13.0, 0.0, 0.0])


def test_reflex_from_the_robot_maps_and_recovers() -> None:
    arm, fake = fr3_arm()
    with arm:
        ramp(arm, np.full(7, 0.5), 2)
        fake.robot.pending_reflex = True
        with pytest.raises(ReflexError, match="cartesian_reflex") as info:
            arm.read_state()
        assert info.value.franka_error == "cartesian_reflex"
        h = arm.health()
        assert not h.ok and h.counters["reflexes"] == 1 and "cartesian_reflex" in h.detail
        with pytest.raises(ReflexError):
            arm.write_torque(np.zeros(7))
        assert arm.read_state().last_error == "cartesian_reflex"
        arm.recover()
        ramp(arm, np.full(7, 0.5), 1)
        assert arm.health().ok


def test_missing_commands_reuse_the_last_and_twenty_stop_the_arm() -> None:
    arm, fake = fr3_arm()
    with arm:
        ramp(arm, np.full(7, 0.3), 1)
        for _ in range(20):  # the first read after a write is not a miss: 19 misses, each re-sent
            arm.read_state()
        assert len(fake.robot.sent) == 20 and all((t == 0.3).all() for t in fake.robot.sent)
        with pytest.raises(CommunicationError, match="20 control ticks"):
            arm.read_state()
        assert arm.health().counters["missed_commands"] == 20


def test_unreachable_robot_is_a_clear_connect_error() -> None:
    fake = FakePylibfranka()
    bench = BenchArmConfig(robot_ip="10.0.0.99")
    arm = fa.FrankaArm(ArmConfig(), bench, backend=fb.PylibfrankaBackend("10.0.0.99", module=fake))
    with pytest.raises(DeviceDisconnectedError, match=r"cannot connect to the Franka at 10\.0\.0\.99.*FCI"):
        arm.connect()
    assert not arm.is_connected
    arm.close()  # idempotent on a never-connected arm


# -- the arm over panda-python's libfranka 0.9 callback loop ---------------------------------
def panda_arm() -> tuple[fa.FrankaArm, FakePandaLibfranka]:
    fake = FakePandaLibfranka()
    backend = fb.PandaPyBackend(BENCH.robot_ip, realtime=False, command_deadline_s=0.05, module=fake)
    bench = BenchArmConfig(robot_ip=BENCH.robot_ip, backend="panda-python", realtime=False, state_timeout_s=2.0)
    return fa.FrankaArm(ArmConfig(), bench, F_T_EE=F_T_EE_MODEL, backend=backend), fake


def test_panda_backend_gives_the_same_loop_around_the_callback() -> None:
    arm, fake = panda_arm()
    with arm:
        target = np.linspace(-2.0, 2.0, 7)
        ramp(arm, target, 4)
        s = arm.read_state()
        np.testing.assert_allclose(s.tau_J_d, target)
        assert fake.control_args == (False, fb.PANDA_CUTOFF_HZ)  # no rate limiter, no filter
        np.testing.assert_allclose(s.O_T_EE, O_T_FLANGE @ F_T_EE_MODEL, atol=1e-12)
        with pytest.raises(TorqueDiscontinuityError):
            arm.write_torque(target + 3.0)
        arm.recover()
        ramp(arm, np.full(7, 0.5), 2)
        fake.robot.pending_reflex = True
        with pytest.raises(ReflexError, match="cartesian_reflex"):
            arm.read_state()
            arm.write_torque(np.full(7, 0.5))
            arm.read_state()
        arm.recover()
        arm.read_state()
    assert not any(t.name == "franka-control" and t.is_alive() for t in threading.enumerate())


# -- the real bindings, where installed ---------------------------------------------------------
def test_pylibfranka_has_the_api_the_driver_uses() -> None:
    fr = pytest.importorskip("pylibfranka", reason="pylibfranka not installed: pip install 'pbhw[bench-fr3]'")
    for name in ("start_torque_control", "read_once", "set_collision_behavior", "set_load", "set_EE", "stop"):
        assert hasattr(fr.Robot, name), name
    assert hasattr(fr.Robot, "automatic_error_recovery")
    assert hasattr(fr.ActiveControlBase, "readOnce") and hasattr(fr.ActiveControlBase, "writeOnce")
    assert hasattr(fr.RealtimeConfig, "kEnforce") and hasattr(fr.RealtimeConfig, "kIgnore")
    for field in ("time", "q", "dq", "tau_J", "tau_J_d", "tau_ext_hat_filtered", "O_T_EE", "F_T_NE", "F_T_EE"):
        assert hasattr(fr.RobotState, field), field
    errors = fr.Errors()
    assert not fe.franka_error_names(errors)
    assert {n.lower() for n in fe.FRANKA_ERROR_NAMES} >= {n for n in dir(errors) if not n.startswith("_")}


def test_panda_python_has_the_api_the_driver_uses() -> None:
    pytest.importorskip("panda_py", reason="panda-python not installed: pip install 'pbhw[bench-panda]'")
    from panda_py import libfranka as lf

    for name in ("control", "read_once", "set_collision_behavior", "set_load", "set_ee", "automatic_error_recovery"):
        assert hasattr(lf.Robot, name), name
    torques = lf.Torques([0.0] * 7)
    torques.motion_finished = True
    assert torques.motion_finished
