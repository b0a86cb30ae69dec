"""The real Franka arm behind :class:`pbhw.interfaces.Arm`: libfranka's 1 kHz torque loop.

Callers see the mock arm's contract (:mod:`pbhw.interfaces.arm`): ``read_state()`` blocks for
the robot's next state (SI units, the robot's ``time``, the host receive time, ``O_T_EE`` 4×4);
``write_torque(tau)`` sends the next torque without gravity, checked first as the robot would:
NaN/Inf or a wrong length is an :class:`~pbhw.errors.InvalidCommandError`, a change above 1 Nm
per tick or a torque beyond the limit stops the loop (:class:`~pbhw.errors.TorqueDiscontinuityError`,
:class:`~pbhw.errors.TorqueLimitError`) until ``recover()``. A missed command re-sends the
previous one (20 in a row: :class:`~pbhw.errors.CommunicationError`); libfranka's errors are
mapped by name (:func:`device_error_from_libfranka`). The torque loop starts at the first
``read_state()``, from a zero command.

Backends: ``pylibfranka`` (extra ``bench-fr3``, Franka Research 3) and ``panda-python`` (extra
``bench-panda``, Panda / FER; its callback loop in a thread, :class:`PandaPyBackend`). On connect
``NE_T_EE`` is set so that ``O_T_EE`` is the model's fingertip; the payload and the collision
thresholds come from the rig config. Vendor packages are imported when the arm is built; a
missing one is a :class:`~pbhw.errors.DeviceError` naming the pip package. In full:
docs/drivers.md.
"""

from __future__ import annotations

import importlib
import logging
import re
import threading
from collections.abc import Callable
from dataclasses import dataclass
from types import ModuleType, SimpleNamespace
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike

from pbhw.clock import Clock, MonotonicClock
from pbhw.control.osc_kernel import torque_command_violation
from pbhw.errors import (
    ArmError,
    CommunicationError,
    DeviceDisconnectedError,
    DeviceError,
    DeviceTimeoutError,
    InvalidCommandError,
    JointLimitError,
    JointVelocityError,
    ReflexError,
    TorqueDiscontinuityError,
    TorqueLimitError,
)
from pbhw.franka_constants import DOF, MAX_MISSED_COMMANDS, TAU_MAX_NM, TAU_RATE_MAX_NM_PER_TICK
from pbhw.interfaces import Arm, requires_connection
from pbhw.interfaces.arm import validate_torque
from pbhw.rig_config import ArmConfig, BenchArmConfig
from pbhw.samples import FloatArray, Health, RobotMode, RobotState

log = logging.getLogger(__name__)

_RATE_EPS_NM = 1e-9  # commands computed to exactly 1 Nm per tick must pass, as on the mock
PANDA_CUTOFF_HZ = 1000.0  # libfranka's kMaxCutoffFrequency: the low-pass filter is off
VENDOR_PACKAGES = {"pylibfranka": ("pylibfranka", "bench-fr3"), "panda-python": ("panda_py", "bench-panda")}
"""backend -> (module, pbhw extra that installs it)."""

# libfranka's error names (franka::Errors, as its string form spells them) -> pbhw's class.
_ERROR_CLASSES: dict[str, type[ArmError]] = {
    "controller_torque_discontinuity": TorqueDiscontinuityError,
    "tau_j_range_violation": TorqueLimitError,
    "joint_position_limits_violation": JointLimitError,
    "joint_velocity_violation": JointVelocityError,
    "cartesian_reflex": ReflexError,
    "joint_reflex": ReflexError,
    "communication_constraints_violation": CommunicationError,
}
FRANKA_ERROR_NAMES = (
    "joint_position_limits_violation",
    "cartesian_position_limits_violation",
    "self_collision_avoidance_violation",
    "joint_velocity_violation",
    "cartesian_velocity_violation",
    "force_control_safety_violation",
    "joint_reflex",
    "cartesian_reflex",
    "max_goal_pose_deviation_violation",
    "max_path_pose_deviation_violation",
    "cartesian_velocity_profile_safety_violation",
    "joint_position_motion_generator_start_pose_invalid",
    "joint_motion_generator_position_limits_violation",
    "joint_motion_generator_velocity_limits_violation",
    "joint_motion_generator_velocity_discontinuity",
    "joint_motion_generator_acceleration_discontinuity",
    "cartesian_position_motion_generator_start_pose_invalid",
    "cartesian_motion_generator_elbow_limit_violation",
    "cartesian_motion_generator_velocity_limits_violation",
    "cartesian_motion_generator_velocity_discontinuity",
    "cartesian_motion_generator_acceleration_discontinuity",
    "cartesian_motion_generator_elbow_sign_inconsistent",
    "cartesian_motion_generator_start_elbow_invalid",
    "cartesian_motion_generator_joint_position_limits_violation",
    "cartesian_motion_generator_joint_velocity_limits_violation",
    "cartesian_motion_generator_joint_velocity_discontinuity",
    "cartesian_motion_generator_joint_acceleration_discontinuity",
    "cartesian_position_motion_generator_invalid_frame",
    "force_controller_desired_force_tolerance_violation",
    "controller_torque_discontinuity",
    "start_elbow_sign_inconsistent",
    "communication_constraints_violation",
    "power_limit_violation",
    "joint_p2p_insufficient_torque_for_planning",
    "tau_J_range_violation",
    "instability_detected",
    "joint_move_in_wrong_direction",
    "cartesian_spline_motion_generator_violation",
    "joint_via_motion_generator_planning_joint_limit_violation",
    "base_acceleration_initialization_timeout",
    "base_acceleration_invalid_reading",
)
"""libfranka's error names (``franka::Errors``), as its string form and its exceptions spell them."""
_CANONICAL = {n.lower(): n for n in FRANKA_ERROR_NAMES}


# -- conversions ------------------------------------------------------------------------------
def matrix_from_column_major(values: ArrayLike) -> FloatArray:
    """libfranka's 16-value column-major homogeneous transform as a (4, 4) matrix."""
    a = np.asarray(values, dtype=float)
    if a.shape != (16,):
        raise DeviceError(f"expected a 16-value column-major transform from libfranka, got shape {a.shape}")
    return a.reshape(4, 4, order="F")


def column_major_from_matrix(T: ArrayLike) -> list[float]:
    """A (4, 4) homogeneous transform as libfranka's 16 column-major values."""
    return [float(x) for x in np.asarray(T, dtype=float).reshape(4, 4).flatten(order="F")]


def franka_error_names(errors: object) -> tuple[str, ...]:
    """libfranka's names of the errors set in ``errors``: a ``franka::Errors`` binding (one
    bool attribute per error) or text that quotes them (its string form, an exception message)."""
    if isinstance(errors, str):
        found = (_CANONICAL.get(w.lower()) for w in re.findall(r"[A-Za-z_]+", errors))
        return tuple(dict.fromkeys(n for n in found if n is not None))
    return tuple(n for n in FRANKA_ERROR_NAMES if bool(getattr(errors, n.lower(), False) or getattr(errors, n, False)))


def arm_error(franka_name: str, message: str) -> ArmError:
    """The pbhw error for libfranka's error ``franka_name`` (``franka_error`` set to it)."""
    cls = _ERROR_CLASSES.get(franka_name.lower(), ArmError)
    err = cls(message)
    err.franka_error = _CANONICAL.get(franka_name.lower(), franka_name)
    return err


def device_error_from_libfranka(exc: BaseException, robot_ip: str) -> DeviceError:
    """Map an exception of a libfranka binding to pbhw's error (the message keeps libfranka's).

    By libfranka's exception class where the binding has them (pylibfranka), else by the message
    (panda-python raises RuntimeError with libfranka's text): a quoted error name gives its
    :class:`ArmError` subclass; network, version and real-time failures a DeviceError that
    says what to do.
    """
    kind = type(exc).__name__
    text = str(exc)
    names = franka_error_names(text)
    if names:
        return arm_error(names[0], f"robot {robot_ip}: {text}")
    low = text.lower()
    if kind == "NetworkException" or "connection" in low or "udp" in low or "tcp" in low:
        return DeviceDisconnectedError(
            f"robot {robot_ip}: {text} (check the robot's FCI address, the network cable, and that FCI is "
            "activated in Desk with the brakes open)"
        )
    if kind == "IncompatibleVersionException" or "incompatible" in low:
        return DeviceError(
            f"robot {robot_ip}: {text}: a Panda (FER, server version 5) needs [bench.arm] backend = 'panda-python' "
            "(libfranka 0.9.2); an FR3 needs backend = 'pylibfranka'"
        )
    if kind == "RealtimeException" or "realtime" in low or "real-time" in low:
        return DeviceError(
            f"robot {robot_ip}: {text} (run on a PREEMPT_RT kernel with real-time privileges, or set "
            "[bench.arm] realtime = false for a dry run)"
        )
    if kind == "ControlException":
        return arm_error("arm_error", f"robot {robot_ip}: {text}")
    return DeviceError(f"robot {robot_ip}: {kind}: {text}")


def _vector(state: Any, field: str) -> FloatArray:
    v = np.array(getattr(state, field), dtype=float)
    if v.shape != (DOF,):
        raise DeviceError(f"libfranka state field {field} has shape {v.shape}, expected ({DOF},)")
    return v


def _seconds(value: Any) -> float:
    return float(value.to_sec()) if hasattr(value, "to_sec") else float(value)


def robot_mode_of(raw_mode: Any) -> RobotMode:
    """pbhw's mode for libfranka's ``RobotMode`` (Move, Reflex, Idle, Guiding, UserStopped,
    AutomaticErrorRecovery, Other)."""
    name = str(getattr(raw_mode, "name", raw_mode)).rsplit(".", 1)[-1].lower()
    if name == "move":
        return RobotMode.MOVE
    if name == "reflex":
        return RobotMode.REFLEX
    return RobotMode.IDLE


def robot_state_from_libfranka(raw: Any, host_time: float, error: str = "") -> RobotState:
    """A :class:`RobotState` from libfranka's ``RobotState`` (either binding, or a snapshot
    with the same attribute names): column-major ``O_T_EE`` to (4, 4), ``time`` (a Duration)
    to [s]; ``error`` (pbhw's stopped state) overrides the mode and the error name."""
    current = franka_error_names(raw.current_errors) or franka_error_names(getattr(raw, "last_motion_errors", ""))
    mode = robot_mode_of(raw.robot_mode)
    if error:
        mode = RobotMode.REFLEX
    return RobotState(
        time=_seconds(raw.time),
        host_time=host_time,
        q=_vector(raw, "q"),
        dq=_vector(raw, "dq"),
        tau_J=_vector(raw, "tau_J"),
        tau_J_d=_vector(raw, "tau_J_d"),
        tau_ext_hat_filtered=_vector(raw, "tau_ext_hat_filtered"),
        O_T_EE=matrix_from_column_major(raw.O_T_EE),
        robot_mode=mode,
        last_error=error or (current[0] if current else ""),
    )


_SNAPSHOT_FIELDS = (
    "time",
    "q",
    "dq",
    "tau_J",
    "tau_J_d",
    "tau_ext_hat_filtered",
    "O_T_EE",
    "F_T_NE",
    "F_T_EE",
    "robot_mode",
)


def _snapshot(state: Any) -> SimpleNamespace:
    """A copy of the fields the driver reads (a callback's state may not outlive the call)."""
    snap = SimpleNamespace(**{f: getattr(state, f) for f in _SNAPSHOT_FIELDS if hasattr(state, f)})
    snap.time = _seconds(state.time)
    snap.current_errors = ",".join(franka_error_names(state.current_errors))
    snap.last_motion_errors = ",".join(franka_error_names(getattr(state, "last_motion_errors", "")))
    return snap


# -- backends ---------------------------------------------------------------------------------
def import_vendor(backend: str) -> ModuleType:
    """The vendor module of ``backend``; a DeviceError naming the package to install if absent."""
    try:
        module, extra = VENDOR_PACKAGES[backend]
    except KeyError:
        raise DeviceError(f"unknown Franka backend {backend!r}; choose one of {sorted(VENDOR_PACKAGES)}") from None
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise DeviceError(
            f"the {backend!r} Franka backend needs the {backend} package, which is not importable here ({exc}); "
            f"install it with `pip install 'pbhw[{extra}]'` (or `pip install {backend}`)"
        ) from exc


@dataclass(frozen=True)
class RobotSettings:
    """What the driver sets on connect (libfranka's ``set_collision_behavior``, ``set_load``,
    ``set_EE``); forces and moments [N, Nm] as (fx, fy, fz, mx, my, mz), transforms column-major."""

    lower_torque_Nm: list[float]
    upper_torque_Nm: list[float]
    lower_force: list[float]
    upper_force: list[float]
    load_mass_kg: float
    load_com_m: list[float]
    load_inertia_kg_m2: list[float]
    NE_T_EE: list[float] | None


class FrankaBackend(Protocol):
    """What :class:`FrankaArm` needs of a libfranka binding (states are binding objects or
    snapshots with libfranka's attribute names). Every method may raise the binding's own
    exceptions; the arm maps them."""

    def open(self) -> None: ...
    def configure(self, settings: RobotSettings) -> None: ...
    def read_idle(self) -> Any: ...
    def start_torque_control(self) -> None: ...
    def read_once(self, timeout_s: float) -> tuple[Any, float]: ...
    def write_once(self, tau_Nm: list[float]) -> None: ...
    def stop(self) -> None: ...
    def recover(self) -> None: ...
    def close(self) -> None: ...
    def counters(self) -> dict[str, int]: ...


class _LibfrankaRobot:
    """What both bindings share: the ``Robot`` connection and its settings (``set_ee_method``:
    the binding's name of libfranka's ``setEE``)."""

    set_ee_method = "set_EE"

    def __init__(self, robot_ip: str, realtime: bool, module: Any) -> None:
        self.robot_ip = robot_ip
        self.realtime = realtime
        self._module = module
        self._robot: Any = None

    def open(self) -> None:
        rt = self._module.RealtimeConfig
        self._robot = self._module.Robot(self.robot_ip, rt.kEnforce if self.realtime else rt.kIgnore)

    def configure(self, settings: RobotSettings) -> None:
        c = settings
        self._robot.set_collision_behavior(c.lower_torque_Nm, c.upper_torque_Nm, c.lower_force, c.upper_force)
        self._robot.set_load(c.load_mass_kg, c.load_com_m, c.load_inertia_kg_m2)
        if c.NE_T_EE is not None:
            getattr(self._robot, self.set_ee_method)(c.NE_T_EE)


class PylibfrankaBackend(_LibfrankaRobot):
    """pylibfranka (FR3): ``start_torque_control()``, ``readOnce()``, ``writeOnce(Torques)``.

    Args:
        robot_ip: FCI address.
        realtime: Enforce real-time scheduling (``RealtimeConfig.kEnforce``).
        module: The pylibfranka module (tests pass a double with the same API).
    """

    def __init__(self, robot_ip: str, realtime: bool = True, module: ModuleType | Any = None) -> None:
        super().__init__(robot_ip, realtime, module if module is not None else import_vendor("pylibfranka"))
        self._ctl: Any = None

    def read_idle(self) -> Any:
        return self._robot.read_once()

    def start_torque_control(self) -> None:
        self._ctl = self._robot.start_torque_control()

    def read_once(self, timeout_s: float) -> tuple[Any, float]:
        state, period = self._ctl.readOnce()  # libfranka's own UDP timeout bounds the wait
        return state, _seconds(period)

    def write_once(self, tau_Nm: list[float]) -> None:
        self._ctl.writeOnce(self._module.Torques(tau_Nm))

    def stop(self) -> None:
        ctl, self._ctl = self._ctl, None
        if ctl is not None and self._robot is not None:
            self._robot.stop()

    def recover(self) -> None:
        self._ctl = None
        self._robot.automatic_error_recovery()

    def close(self) -> None:
        self._ctl = None
        self._robot = None  # pylibfranka closes the connection when the Robot is released

    def counters(self) -> dict[str, int]:
        return {}


class PandaPyBackend(_LibfrankaRobot):
    """panda-python's libfranka 0.9.2 (Panda / FER) in ``readOnce``/``writeOnce`` form around
    its callback loop (see the module docstring).

    Args:
        robot_ip: FCI address.
        realtime: Enforce real-time scheduling.
        command_deadline_s: How long the robot's callback waits for the next command [s]
            before it re-sends the previous one.
        module: panda-python's ``libfranka`` module (tests pass a double with the same API).
    """

    set_ee_method = "set_ee"

    def __init__(
        self, robot_ip: str, realtime: bool = True, command_deadline_s: float = 7e-4, module: Any = None
    ) -> None:
        if module is None:
            module = importlib.import_module(import_vendor("panda-python").__name__ + ".libfranka")
        super().__init__(robot_ip, realtime, module)
        self.command_deadline_s = command_deadline_s
        self._cond = threading.Condition()
        self._thread: threading.Thread | None = None
        self._state: tuple[Any, float] | None = None
        self._command: list[float] = [0.0] * DOF
        self._fresh_command = False
        self._stopping = False
        self._failure: BaseException | None = None
        self._late = 0

    def read_idle(self) -> Any:
        return _snapshot(self._robot.read_once())

    def start_torque_control(self) -> None:
        with self._cond:
            self._state, self._failure, self._stopping = None, None, False
            self._command, self._fresh_command = [0.0] * DOF, False
        self._thread = threading.Thread(target=self._run, name="franka-control", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            self._robot.control(self._callback, False, PANDA_CUTOFF_HZ)
        except Exception as exc:  # the binding raises RuntimeError with libfranka's message
            with self._cond:
                self._failure = exc
        finally:
            with self._cond:
                self._stopping = True
                self._cond.notify_all()

    def _callback(self, state: Any, period: Any) -> Any:
        with self._cond:
            self._state = (_snapshot(state), _seconds(period))
            self._cond.notify_all()
            if not self._cond.wait_for(lambda: self._fresh_command or self._stopping, self.command_deadline_s):
                self._late += 1
            self._fresh_command = False
            torques = self._module.Torques(self._command)
            if self._stopping:
                torques.motion_finished = True
            return torques

    def read_once(self, timeout_s: float) -> tuple[Any, float]:
        with self._cond:
            if not self._cond.wait_for(lambda: self._state is not None or self._stopping, timeout_s):
                raise DeviceTimeoutError(f"robot {self.robot_ip}: no state within {timeout_s * 1e3:.0f} ms")
            if self._failure is not None:
                raise self._failure
            if self._state is None:
                raise DeviceDisconnectedError(f"robot {self.robot_ip}: the control loop ended")
            state, self._state = self._state, None
            return state

    def write_once(self, tau_Nm: list[float]) -> None:
        with self._cond:
            if self._failure is not None:
                raise self._failure
            self._command, self._fresh_command = tau_Nm, True
            self._cond.notify_all()

    def stop(self) -> None:
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=1.0)
            if thread.is_alive() and self._robot is not None:
                self._robot.stop()
                thread.join(timeout=1.0)

    def recover(self) -> None:
        self.stop()
        self._robot.automatic_error_recovery()

    def close(self) -> None:
        self.stop()
        self._robot = None

    def counters(self) -> dict[str, int]:
        return {"late_commands": self._late}


BACKENDS: dict[str, Callable[[str, bool], FrankaBackend]] = {
    "pylibfranka": PylibfrankaBackend,
    "panda-python": PandaPyBackend,
}


# -- the arm ----------------------------------------------------------------------------------
class FrankaArm(Arm):
    """A real Franka behind the :class:`~pbhw.interfaces.Arm` interface (module docstring).

    Args:
        arm: ``[arm]``: control period and collision thresholds.
        bench: ``[bench.arm]``: robot address, backend, real-time, load, state timeout.
        F_T_EE: Flange-to-end-effector transform (4, 4) [m] of the model's ``O_T_EE`` frame;
            None leaves the robot's end-effector setting as it is.
        clock: Host clock for ``host_time`` (default: monotonic).
        backend: A ready backend (tests); default: the one named in ``bench.backend``.
        name: Device name.
    """

    def __init__(
        self,
        arm: ArmConfig,
        bench: BenchArmConfig,
        *,
        F_T_EE: FloatArray | None = None,
        clock: Clock | None = None,
        backend: FrankaBackend | None = None,
        name: str = "arm",
    ) -> None:
        super().__init__(name)
        self.config = arm
        self.bench = bench
        self.robot_ip = bench.robot_ip
        self.clock = clock or MonotonicClock()
        self.F_T_EE = None if F_T_EE is None else np.array(F_T_EE, dtype=float)
        self._backend = backend if backend is not None else BACKENDS[bench.backend](bench.robot_ip, bench.realtime)
        self._connected = False
        self._controlling = False
        self._tau_cmd = np.zeros(DOF)
        self._written = True
        self._missed = 0
        self._error: ArmError | None = None
        self._counters = {"ticks": 0, "lost_ticks": 0, "errors": 0, "reflexes": 0, "missed_commands": 0}

    # -- lifecycle ---------------------------------------------------------------------------
    @property
    def is_connected(self) -> bool:
        return self._connected

    @property
    def control_period_s(self) -> float:
        return self.config.control_period_s

    @property
    def collision_thresholds(self) -> tuple[np.ndarray, float]:
        return np.array(self.config.collision_torque_threshold_Nm), self.config.collision_force_threshold_N

    @property
    def error(self) -> ArmError | None:
        """The error that stopped the arm, or None."""
        return self._error

    def _mapped(self, exc: BaseException) -> DeviceError:
        if isinstance(exc, DeviceError):
            return exc
        return device_error_from_libfranka(exc, self.robot_ip)

    def connect(self) -> None:
        if self._connected:
            return
        try:
            self._backend.open()
            idle = self._backend.read_idle()
            self._backend.configure(self._robot_settings(idle))
            self._check_end_effector(self._backend.read_idle())
        except Exception as exc:
            self._backend.close()
            err = self._mapped(exc)
            raise type(err)(f"cannot connect to the Franka at {self.robot_ip}: {err}") from exc
        self._connected = True
        self._controlling = False
        self._tau_cmd = np.zeros(DOF)
        self._written, self._missed, self._error = True, 0, None

    def _robot_settings(self, idle: Any) -> RobotSettings:
        torque = [float(x) for x in self.config.collision_torque_threshold_Nm]
        f, m = self.config.collision_force_threshold_N, self.bench.collision_moment_threshold_Nm
        force = [f, f, f, m, m, m]
        NE_T_EE = None
        if self.F_T_EE is not None:
            F_T_NE = matrix_from_column_major(idle.F_T_NE)
            NE_T_EE = column_major_from_matrix(np.linalg.inv(F_T_NE) @ self.F_T_EE)
        b = self.bench
        return RobotSettings(
            torque, torque, force, force, b.load_mass_kg, list(b.load_com_m), list(b.load_inertia_kg_m2), NE_T_EE
        )

    def _check_end_effector(self, idle: Any) -> None:
        if self.F_T_EE is None or not hasattr(idle, "F_T_EE"):
            return
        got = matrix_from_column_major(idle.F_T_EE)
        if np.abs(got - self.F_T_EE).max() > 1e-6:
            raise DeviceError(
                f"the robot's F_T_EE after set_EE is\n{got}\nnot the model's\n{self.F_T_EE}; check Desk's end-effector "
                "setting"
            )

    def close(self) -> None:
        if not self._connected:
            return
        self._connected = False
        try:
            if self._controlling:
                self._backend.stop()
        except Exception as exc:  # closing must not raise; the robot stops by itself anyway
            log.warning("%s: stopping the torque loop failed: %s", self.name, exc)
        finally:
            self._controlling = False
            self._backend.close()

    def health(self) -> Health:
        err = self._error
        detail = f"robot {self.robot_ip}: " + ("ok" if err is None else f"stopped: {err.franka_error}: {err}")
        counters = dict(self._counters)
        counters.update(self._backend.counters())
        return Health(self._connected, self._connected and err is None, detail, counters)

    # -- contract ----------------------------------------------------------------------------
    def _stop(self, error: DeviceError) -> DeviceError:
        """End the torque loop; an :class:`ArmError` also enters the stopped state (the robot
        holds; every write raises until recover())."""
        if isinstance(error, ArmError) and self._error is None:
            self._error = error
            self._counters["errors"] += 1
            if isinstance(error, ReflexError):
                self._counters["reflexes"] += 1
        self._end_loop()
        return error

    def _end_loop(self) -> None:
        if self._controlling:
            self._controlling = False
            try:
                self._backend.stop()
            except Exception as exc:
                log.warning("%s: stopping the torque loop failed: %s", self.name, exc)
        self._tau_cmd = np.zeros(DOF)

    @requires_connection
    def read_state(self) -> RobotState:
        if self._error is not None:
            try:
                raw = self._backend.read_idle()
            except Exception as exc:
                raise self._mapped(exc) from exc
            return robot_state_from_libfranka(raw, self.clock.now(), self._error.franka_error)
        try:
            if not self._controlling:
                self._backend.start_torque_control()
                self._controlling = True
            elif not self._written:
                self._missed += 1
                self._counters["missed_commands"] += 1
                if self._missed >= MAX_MISSED_COMMANDS:
                    raise self._stop(CommunicationError(f"{self._missed} control ticks in a row without a command"))
                self._backend.write_once([float(x) for x in self._tau_cmd])  # the robot would reuse it too
            raw, period_s = self._backend.read_once(self.bench.state_timeout_s)
        except DeviceError as exc:
            if isinstance(exc, ArmError):
                raise
            raise self._stop(exc) from None
        except Exception as exc:
            raise self._stop(self._mapped(exc)) from exc
        now = self.clock.now()
        self._written = False
        self._counters["ticks"] += 1
        lost = round(period_s / self.config.control_period_s) - 1
        if lost > 0:
            self._counters["lost_ticks"] += lost
        return robot_state_from_libfranka(raw, now)

    @requires_connection
    def write_torque(self, tau_Nm: ArrayLike) -> None:
        tau = validate_torque(tau_Nm)
        if self._error is not None:
            raise type(self._error)(f"arm is stopped ({self._error}); call recover() first")
        code = torque_command_violation(tau, self._tau_cmd, TAU_RATE_MAX_NM_PER_TICK + _RATE_EPS_NM, TAU_MAX_NM)
        if 0 <= code < 100:
            step = abs(tau[code] - self._tau_cmd[code])
            raise self._stop(
                arm_error(
                    "controller_torque_discontinuity",
                    f"joint {code + 1} torque jumped {step:.3f} Nm in one tick (limit {TAU_RATE_MAX_NM_PER_TICK} Nm "
                    "per tick); not sent, the torque loop is stopped",
                )
            )
        if code >= 100:
            j = code - 100
            raise self._stop(
                arm_error(
                    "tau_J_range_violation",
                    f"joint {j + 1} torque {tau[j]:.2f} Nm beyond its limit ±{TAU_MAX_NM[j]} Nm; not sent",
                )
            )
        if not self._controlling:
            if tau.any():
                raise InvalidCommandError(
                    f"{self.name}: the torque loop starts at the first read_state(); before it only a zero command "
                    "is accepted (not sent)"
                )
            return
        try:
            self._backend.write_once([float(x) for x in tau])
        except Exception as exc:
            raise self._stop(self._mapped(exc)) from exc
        self._tau_cmd = tau.copy()
        self._written = True
        self._missed = 0

    @requires_connection
    def recover(self) -> None:
        self._end_loop()
        try:
            self._backend.recover()
        except Exception as exc:
            raise self._mapped(exc) from exc
        self._error = None
        self._tau_cmd = np.zeros(DOF)
        self._missed = 0
        self._written = True
