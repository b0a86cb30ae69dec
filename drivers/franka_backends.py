"""The libfranka bindings behind :class:`~pbhw.drivers.franka_arm.FrankaArm`, one
``readOnce``/``writeOnce`` interface (:class:`FrankaBackend`) over both.

``pylibfranka`` (extra ``bench-fr3``, Franka Research 3: :class:`PylibfrankaBackend`) has that
interface itself; ``panda-python`` (extra ``bench-panda``, Panda / FER, libfranka 0.9.2) only a
callback loop, which :class:`PandaPyBackend` runs in its own thread, handing each state out and
the next command back to the callback (a late command is replaced by the previous one). Vendor
packages are imported when a backend is built; a missing one is a
:class:`~pbhw.errors.DeviceError` naming the pip package. In full: docs/drivers.md.
"""

from __future__ import annotations

import importlib
import threading
from collections.abc import Callable
from dataclasses import dataclass
from types import ModuleType
from typing import Any, Protocol

from pbhw.drivers.libfranka_state import state_snapshot, to_seconds
from pbhw.errors import DeviceDisconnectedError, DeviceError, DeviceTimeoutError
from pbhw.franka_constants import DOF

PANDA_CUTOFF_HZ = 1000.0  # libfranka's kMaxCutoffFrequency: the low-pass filter is off
VENDOR_PACKAGES = {"pylibfranka": ("pylibfranka", "bench-fr3"), "panda-python": ("panda_py", "bench-panda")}
"""backend -> (module, pbhw extra that installs it)."""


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
        return state, to_seconds(period)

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
        return state_snapshot(self._robot.read_once())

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
            self._state = (state_snapshot(state), to_seconds(period))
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
