"""The sim rig's sensor board at the wire (``[board] transport = "wire"``).

``rig.board`` is then the real host driver,
:class:`~pbhw.drivers.sensor_board_serial.SerialSensorBoard`, on a pty served by
:class:`~pbhw.sim.board_wire_mock.WireBoardMock`: handshake, framing, CRC, heartbeats,
reconnection and staleness are the bench's code paths, exercised during sim trials.
:class:`WireBoardBackend` is the sim side the rig starts before its devices (``Rig.backends``).
After every control tick it publishes one immutable :class:`WorldSnapshot` for the board's
thread (never a live ``MjData``), applies the board's faults on the simulation clock
(:class:`WireFaultSequencer`: ``cable_pull``, ``board_reset``), wakes the board and lights the
world's LED from the board's schedule, and paces the world to the wall clock
(:class:`RealTimePacer`). The driver's clock is the rig's (simulation time).

Not reproducible bit for bit (threads and a pty), the LED at tick resolution, edge reports a
few ticks late: ``lockstep`` stays the default. In full: docs/sim.md.
"""

from __future__ import annotations

import logging
import shutil
import subprocess
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import mujoco

from pbhw.clock import Clock, SimClock
from pbhw.drivers.sensor_board_serial import SerialSensorBoard
from pbhw.errors import ConfigError
from pbhw.franka_constants import FINGER_LED
from pbhw.interfaces import Device
from pbhw.rig_config import RigConfig
from pbhw.samples import Health
from pbhw.sim.board_wire_mock import JOINT_SENSOR, WireBoardMock
from pbhw.sim.faults import FaultInjector, device_rng
from pbhw.sim.world import SimWorld

log = logging.getLogger(__name__)

WIRE_FAULT_KINDS = ("board_reset", "cable_pull", "garbage")
"""Fault kinds of the wire-level board (and only of it)."""


@dataclass(frozen=True, slots=True)
class WorldSnapshot:
    """What the board measures, as of one control tick: simulation time [s] and the task
    object's joint angle [rad]."""

    time_s: float
    object_angle_rad: float


class PublishedWorldState:
    """The newest :class:`WorldSnapshot`, written by the lockstep loop, read by any thread."""

    def __init__(self, world: SimWorld) -> None:
        self._world = world
        self._snapshot = WorldSnapshot(world.time_s, world.object_angle_rad())

    def publish(self) -> None:
        """Copy the world's state now (lockstep thread, between steps) and publish it."""
        self._snapshot = WorldSnapshot(self._world.time_s, self._world.object_angle_rad())

    @property
    def snapshot(self) -> WorldSnapshot:
        """The newest published snapshot (one whole tick's state)."""
        return self._snapshot

    def read_angle_rad(self) -> float:
        """The published object angle [rad] (the board's ``read_angle_rad``)."""
        return self._snapshot.object_angle_rad

    def time_s(self) -> float:
        """The published simulation time [s] (the board's clock)."""
        return self._snapshot.time_s


class RealTimePacer:
    """Sleeps in the lockstep loop so that simulation time never runs ahead of the wall clock
    by more than ``slack_s`` [s] over any stretch. A slower simulation is not sped up later
    (the reference restarts whenever it falls behind), so it never runs faster than real time.
    """

    def __init__(self, clock: Clock, slack_s: float = 0.002) -> None:
        self._clock = clock
        self.slack_s = slack_s
        self.slept_s = 0.0
        self.restart()

    def restart(self) -> None:
        self._sim0 = self._clock.now()
        self._wall0 = time.monotonic()

    def __call__(self) -> None:
        ahead_s = (self._clock.now() - self._sim0) - (time.monotonic() - self._wall0)
        if ahead_s > self.slack_s:
            time.sleep(ahead_s)
            self.slept_s += ahead_s
        elif ahead_s < -self.slack_s:
            self.restart()


class WireFaultSequencer:
    """Applies the board's ``cable_pull``, ``board_reset`` and ``garbage`` windows (simulation
    time) to the mock: each edge of a window is applied at the first control tick at or after
    it. Inside a ``garbage`` window each byte the board sends has a bit flipped with the fault's
    ``probability`` (the mock's own ``corrupt_ppm`` outside it)."""

    def __init__(self, mock: WireBoardMock, faults: FaultInjector, clock: Clock) -> None:
        self.mock = mock
        self.faults = faults
        self.clock = clock
        self._pulled = False
        self._off = False
        self._base_corrupt_ppm = mock.corrupt_ppm
        self._garbage: float | None = None
        self.applied: list[tuple[float, str]] = []
        """(simulation time [s], what) of every fault edge applied, in order."""

    def __call__(self) -> None:
        if self.faults.empty:
            return
        t_s = self.clock.now()
        pulled = self.faults.active("cable_pull", t_s) is not None
        off = self.faults.active("board_reset", t_s) is not None
        if pulled != self._pulled:
            self._pulled = pulled
            if pulled:
                self.mock.pull_cable(None)
            else:
                self.mock.plug_cable()
            self._note(t_s, "cable pulled" if pulled else "cable plugged in")
        if off != self._off:
            self._off = off
            if off:
                self.mock.power_off()
            else:
                self.mock.power_on()
            self._note(t_s, "board powered off" if off else "board powered on (boots)")
        fault = self.faults.active("garbage", t_s)
        garbage = None if fault is None else fault.probability
        if garbage != self._garbage:
            self._garbage = garbage
            self.mock.corrupt_ppm = self._base_corrupt_ppm if garbage is None else round(garbage * 1e6)
            self._note(t_s, "line clean" if garbage is None else f"line noise: bit flips in {garbage:.0%} of bytes")

    def _note(self, t_s: float, what: str) -> None:
        self.applied.append((t_s, what))
        log.info("wire board fault at %.3f s: %s", t_s, what)


def check_board_faults(config: RigConfig) -> None:
    """ConfigError when a wire-only fault kind is addressed to a lockstep board."""
    if config.board.transport == "wire":
        return
    for i, f in enumerate(config.faults):
        if f.device == "board" and f.kind in WIRE_FAULT_KINDS:
            raise ConfigError(
                f"faults[{i}].kind",
                f'{f.kind!r} is a fault of the wire-level board: set [board] transport = "wire" in the rig '
                "config (the lockstep board has drop, late and disconnect)",
            )


class WireBoardBackend(Device):
    """The sim side of the wire board: the mock on its pty, the world-state hand-over, the
    fault windows and the pacing (see the module docstring). A rig backend: connected before
    the devices (the driver needs the pty), closed after them.

    Args:
        world: The simulated world (task object, clock, tick hooks, seed).
        config: The rig config (``board`` and the faults addressed to ``board``).
        name: The board's device name (selects its faults).
    """

    def __init__(self, world: SimWorld, config: RigConfig, name: str = "board") -> None:
        super().__init__(f"{name}_wire_mock")
        try:
            sensor = JOINT_SENSOR[world.task.joint]
        except KeyError:
            raise ConfigError(
                "task", f"no reward sensor for joint {world.task.joint!r}; known: {sorted(JOINT_SENSOR)}"
            ) from None
        self.world = world
        self.state = PublishedWorldState(world)
        rng = device_rng(world, f"{name}_wire")
        self._dir = Path(tempfile.mkdtemp(prefix="pbhw-wire-board-"))
        self.link = self._dir / "board.pty"
        try:
            self.mock = WireBoardMock(
                self.state.read_angle_rad,
                sensor,
                link=self.link,
                drift_ppm=config.board.clock_drift_ppm,
                seed=int(rng.integers(2**31)),
                codec=config.board.wire_codec,
                clock_s=self.state.time_s,
            )
        except (OSError, subprocess.CalledProcessError) as exc:
            shutil.rmtree(self._dir, ignore_errors=True)
            raise ConfigError(
                "board.wire_codec",
                f"the 'c' codec builds firmware/protocol/pbproto.c as a shared library and needs gcc and make "
                f'(apt-get install gcc make); or set wire_codec = "python" ({exc})',
            ) from exc
        injector = FaultInjector(config.faults, name, rng, allowed_kinds=WIRE_FAULT_KINDS)
        self.faults = WireFaultSequencer(self.mock, injector, world.clock)
        self.pacer = RealTimePacer(world.clock)
        led_id = int(mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_LIGHT, FINGER_LED))
        if led_id < 0:
            raise ConfigError("arm", f"the scene has no light {FINGER_LED!r} (the finger LED)")
        self._led_id = led_id
        self.led_switches = 0
        self._connected = False
        self._lock = threading.Lock()

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        """Publish the world state, start the board (its pty appears behind :attr:`link`) and
        hook into the lockstep loop."""
        with self._lock:
            if self._connected:
                return
            self._dir.mkdir(exist_ok=True)
            self.state.publish()
            self.mock.start()
            self.pacer.restart()
            self.world.add_tick_hook(self._on_tick)
            self._connected = True

    def close(self) -> None:
        """Unhook, stop the board, remove its pty link. Idempotent."""
        with self._lock:
            if not self._connected:
                return
            self.world.remove_tick_hook(self._on_tick)
            self._light(False)
            self.mock.stop()
            shutil.rmtree(self._dir, ignore_errors=True)
            self._connected = False

    def health(self) -> Health:
        m = self.mock
        counters = {
            "tx_bytes": m.tx_bytes, "corrupted_bytes": m.corrupted, "cable_pulls": m.cable_pulls,
            "power_cycles": m.power_cycles, "fault_edges": len(self.faults.applied),
            "led_switches": self.led_switches,
        }  # fmt: skip
        if not self._connected:
            return Health(False, False, "stopped", counters)
        state = ("cable in" if m.cable_in else "cable pulled") + (", powered" if m.powered else ", powered off")
        return Health(True, True, state, counters)

    def _light(self, on: bool) -> None:
        """Switch the world's finger LED (counted when it changes)."""
        active = self.world.model.light_active
        if bool(active[self._led_id]) != on:
            active[self._led_id] = 1 if on else 0
            self.led_switches += 1

    def _on_tick(self) -> None:
        self.state.publish()
        self.faults()
        self.mock.wake()
        self._light(self.mock.led_on_at(self.mock.board_us()))
        self.pacer()


def build_wire_board(
    world: SimWorld, config: RigConfig, name: str = "board"
) -> tuple[SerialSensorBoard, WireBoardBackend]:
    """The real serial driver on a wire-level mock of ``world``'s board, and that mock's backend
    (connect the backend first). The driver's clock is the world's (simulation time)."""
    backend = WireBoardBackend(world, config, name)
    clock: SimClock = world.clock
    board = SerialSensorBoard(
        str(backend.link), name=name, sample_rate_Hz=int(config.board.sample_rate_Hz), clock=clock
    )
    return board, backend
