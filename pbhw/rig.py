"""A rig: every device of one setup, assembled from a validated config.

``open_rig("sim", task=..., seed=...)`` gives the MuJoCo rig; a bench rig is the same call
with the bench config file. Callers use the same attributes either way:

* ``rig.arm`` (:class:`~pbhw.interfaces.Arm`), ``rig.finger_camera``
  (:class:`~pbhw.interfaces.RgbCamera`), ``rig.fixed_camera``
  (:class:`~pbhw.interfaces.RgbdCamera`), ``rig.board``
  (:class:`~pbhw.interfaces.SensorBoard`: reward sensors and finger LED);
* ``rig.clock``, ``rig.config``, ``rig.kinematics`` (Pinocchio, from the arm's MJCF);
* ``rig.world``: the :class:`~pbhw.sim.world.SimWorld` on the sim rig, ``None`` on the bench;
* ``rig.backends``: what the devices talk to that is not a device itself (the sim's wire-level
  board mock behind ``rig.board`` with ``[board] transport = "wire"``): connected before the
  devices, closed after them.

Builders register by rig kind (:func:`register_rig`); there is no if/elif factory.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any, Self

from pbhw.clock import Clock
from pbhw.control.kinematics import ArmKinematics
from pbhw.errors import ConfigError
from pbhw.interfaces import Arm, Device, RgbCamera, RgbdCamera, SensorBoard
from pbhw.rig_config import RIG_KINDS, RigConfig, default_config_path, load_rig_config

if TYPE_CHECKING:
    from pbhw.sim.world import SimWorld


@dataclass
class Rig:
    """The devices of one rig; a context manager that connects them all and always closes
    them (in reverse order) on exit."""

    config: RigConfig
    clock: Clock
    kinematics: ArmKinematics
    arm: Arm
    finger_camera: RgbCamera
    fixed_camera: RgbdCamera
    board: SensorBoard
    world: SimWorld | None = None
    backends: tuple[Device, ...] = ()
    truth_calibrations: Callable[[Path], tuple[dict[str, Path], str]] | None = None
    """Sim only: writes the scene's ground-truth camera calibration files into a folder and
    returns their paths by device name and the method they record (the sensing pipeline fills
    a missing calibration through it, without importing the simulator)."""
    _opened: list[Device] = field(default_factory=list, repr=False)

    @property
    def devices(self) -> tuple[Device, ...]:
        return (self.arm, self.board, self.finger_camera, self.fixed_camera)

    def connect(self) -> None:
        try:
            for dev in (*self.backends, *self.devices):
                dev.connect()
                self._opened.append(dev)
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        while self._opened:
            self._opened.pop().close()

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


RigBuilder = Callable[[RigConfig], Rig]
_BUILDERS: dict[str, RigBuilder] = {}
# Builders that live in modules imported on first use (keeps `import pbhw` light).
_LAZY_BUILDERS: dict[str, str] = {
    "sim": "pbhw.sim.sim_rig:build_sim_rig",
    "bench": "pbhw.drivers.bench_rig:build_bench_rig",
}


def register_rig(kind: str, builder: RigBuilder) -> None:
    """Register the builder of a rig kind."""
    _BUILDERS[kind] = builder


def _builder(kind: str) -> RigBuilder:
    if kind not in _BUILDERS and kind in _LAZY_BUILDERS:
        module, attr = _LAZY_BUILDERS[kind].split(":")
        register_rig(kind, getattr(importlib.import_module(module), attr))
    try:
        return _BUILDERS[kind]
    except KeyError:
        raise ConfigError(
            "kind",
            f"no builder for rig kind {kind!r} in this installation; available: "
            f"{sorted(set(_BUILDERS) | set(_LAZY_BUILDERS))}",
        ) from None


def prepare_rig(kind: str) -> None:
    """Import the builder of a rig kind now (a worker process's warm-up before its first rig)."""
    _builder(kind)


# Checks a rig kind makes of a config before building from it (the same ones its builder makes).
_LAZY_CHECKS: dict[str, str] = {"sim": "pbhw.sim.sim_rig:check_sim_config"}


def check_rig_config(config: RigConfig) -> None:
    """Refuse, without building anything, a config its rig's builder would refuse: e.g. a fault
    addressed to a device that has no such kind. Lets a parent process (``pbhw eval``) reject
    what its workers would fail on.

    Raises:
        ConfigError: naming the field.
    """
    target = _LAZY_CHECKS.get(config.kind)
    if target is None:
        if config.faults:
            raise ConfigError("faults", f"faults are injected into the sim rig's mocks only, not a {config.kind} rig")
        return
    module, attr = target.split(":")
    getattr(importlib.import_module(module), attr)(config)


def resolve_config(kind_or_path: str | Path = "sim", **overrides: Any) -> RigConfig:
    """The validated config for a rig kind's shipped default or a config file, with
    top-level fields (``task``, ``seed``, ...) overridden."""
    text = str(kind_or_path)
    if text in RIG_KINDS:
        path = default_config_path(text)
        if not path.exists():
            raise ConfigError(
                "kind", f"no shipped config for the {text!r} rig; pass the path of your rig's config file"
            )
    elif text.endswith(".toml"):
        path = Path(text)
    else:
        raise ConfigError("kind", f"{text!r} is neither a rig kind {list(RIG_KINDS)} nor a .toml config file")
    config = load_rig_config(path)
    changes = {k: v for k, v in overrides.items() if v is not None}
    return config.replace(**changes) if changes else config


def open_rig(
    kind_or_path: str | Path = "sim",
    *,
    task: str | None = None,
    seed: int | None = None,
    config: RigConfig | None = None,
) -> Rig:
    """Build the rig (not yet connected; use it as a context manager).

    Args:
        kind_or_path: ``"sim"``, ``"bench"``, or the path of a rig config file.
        task: Task scene (``open_cap``, ``turn_dial``, ``turn_breaker``); default from config.
        seed: Seed of every random stream of the rig; default from config.
        config: A ready config; overrides ``kind_or_path``.
    """
    if config is None:
        config = resolve_config(kind_or_path, task=task, seed=seed)
    elif task is not None or seed is not None:
        config = config.replace(**{k: v for k, v in (("task", task), ("seed", seed)) if v is not None})
    return _builder(config.kind)(config)
