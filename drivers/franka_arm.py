"""The real Franka arm behind :class:`pbhw.interfaces.Arm`: libfranka's 1 kHz torque loop.

Callers see the mock arm's contract (:mod:`pbhw.interfaces.arm`): ``read_state()`` blocks for
the robot's next state (SI units, the robot's ``time``, the host receive time, ``O_T_EE`` 4×4);
``write_torque(tau)`` sends the next torque without gravity, checked first as the robot would:
NaN/Inf or a wrong length is an :class:`~pbhw.errors.InvalidCommandError`, a change above 1 Nm
per tick or a torque beyond the limit stops the loop (:class:`~pbhw.errors.TorqueDiscontinuityError`,
:class:`~pbhw.errors.TorqueLimitError`) until ``recover()``. A missed command re-sends the
previous one (20 in a row: :class:`~pbhw.errors.CommunicationError`); libfranka's errors are
mapped by name (:func:`~pbhw.drivers.libfranka_errors.device_error_from_libfranka`). The torque
loop starts at the first ``read_state()``, from a zero command.

Backends (:mod:`pbhw.drivers.franka_backends`): ``pylibfranka`` (extra ``bench-fr3``, Franka
Research 3) and ``panda-python`` (extra ``bench-panda``, Panda / FER; its callback loop in a
thread). On connect ``NE_T_EE`` is set so that ``O_T_EE`` is the model's fingertip; the payload
and the collision thresholds come from the rig config. Vendor packages are imported when the arm
is built; a missing one is a :class:`~pbhw.errors.DeviceError` naming the pip package. In full:
docs/drivers.md.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from pbhw.clock import Clock, MonotonicClock
from pbhw.control.osc_kernel import torque_command_violation
from pbhw.drivers.franka_backends import BACKENDS, FrankaBackend, RobotSettings
from pbhw.drivers.libfranka_errors import arm_error, device_error_from_libfranka
from pbhw.drivers.libfranka_state import column_major_from_matrix, matrix_from_column_major, robot_state_from_libfranka
from pbhw.errors import ArmError, CommunicationError, DeviceError, InvalidCommandError, ReflexError
from pbhw.franka_constants import DOF, MAX_MISSED_COMMANDS, TAU_MAX_NM, TAU_RATE_MAX_NM_PER_TICK
from pbhw.interfaces import Arm, requires_connection
from pbhw.interfaces.arm import validate_torque
from pbhw.rig_config import ArmConfig, BenchArmConfig
from pbhw.samples import FloatArray, Health, RobotState

log = logging.getLogger(__name__)

_RATE_EPS_NM = 1e-9  # commands computed to exactly 1 Nm per tick must pass, as on the mock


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
