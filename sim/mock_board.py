"""A sample-level mock of the sensor board: reward sensors read from the task object's joint,
the finger LED toggled in the MuJoCo model (the wire-level board is
:mod:`pbhw.sim.board_wire_mock`).

The board has its own clock, ``board_time_s = world_time_s * (1 + clock_drift_ppm * 1e-6) +
clock_offset_s``; reward samples are taken every ``1 / sample_rate_Hz`` of board time and go
stale on the host clock. Only the task object is measured; the breaker's ``breaker_on`` is a
debounced Schmitt trigger on its volts (:mod:`pbhw.sim.breaker_debouncer`). LED blink patterns
are scheduled on the board clock (optionally pseudo-random, :mod:`pbhw.sim.led_blink`) and
reported as :class:`~pbhw.samples.LedEdge`; :func:`led_on_fraction` gives the lit fraction of
any interval of world time, which the finger camera mock integrates. Faults: ``drop``,
``late``, ``disconnect``.

In full (clocks, readings, the LED schedule, faults): docs/sim.md.
"""

from __future__ import annotations

import dataclasses
import math
import weakref
from collections import deque
from collections.abc import Iterator

import mujoco

from pbhw.errors import ConfigError, DeviceDisconnectedError, InvalidArgumentError, InvalidCommandError, StaleDataError
from pbhw.franka_constants import FINGER_LED
from pbhw.interfaces import BoardInfo, LedPattern, SensorBoard, requires_connection
from pbhw.rig_config import BoardConfig
from pbhw.samples import Health, LedEdge, RewardSample
from pbhw.sim.breaker_debouncer import BREAKER_DEBOUNCE_S, BreakerDebouncer
from pbhw.sim.faults import DelayLine, FaultInjector, device_rng
from pbhw.sim.led_blink import led_half_periods_s, lit_fraction
from pbhw.sim.world import SimWorld

FIRMWARE_VERSION = "sim-0.1"
PROTOCOL_VERSION = 1

BOARD_FAULT_KINDS = ("drop", "late", "disconnect")
"""Fault kinds the board accepts."""

BREAKER_ON_VOLTS = 5.0
"""Breaker output in [V] while the rocker is past centre."""

# Which RewardSample field the task object's joint drives.
_JOINT_SENSOR = {"cap_hinge": "cap", "dial_joint": "dial", "breaker_lever": "breaker"}
_TIME_EPS_S = 1e-9
_LIGHT_LOG_LEN = 64  # physical switches kept for exposure queries (>> one exposure's worth)


def _check_pattern(pattern: LedPattern) -> None:
    if not (math.isfinite(pattern.period_s) and pattern.period_s > 0.0):
        raise InvalidCommandError(f"LED period_s must be finite and > 0, got {pattern.period_s}")
    if not 0.0 < pattern.duty < 1.0:
        raise InvalidCommandError(f"LED duty must be in (0, 1), got {pattern.duty}")


@dataclasses.dataclass(frozen=True)
class _Taken:
    """A reward sample with the host time at which it was taken (for staleness)."""

    sample: RewardSample
    taken_host_s: float


class MockSensorBoard(SensorBoard):
    """The sensor board in simulation (reward sensors + finger LED), in lockstep with the
    world.

    Args:
        world: The simulated world (its task object and the ``finger_led`` light).
        config: Sample rate, default LED pattern, board clock offset and drift.
        name: Device name: selects the faults addressed to it and names its random stream.

    ``counters`` (also in :meth:`health`): ``samples`` delivered, ``dropped`` samples,
    ``late`` reports (samples and edges), ``edges`` switched, ``edges_dropped`` edge reports,
    ``disconnected`` reports lost while the link was down, ``stale_reads``.
    """

    def __init__(self, world: SimWorld, config: BoardConfig, name: str = "board") -> None:
        super().__init__(name)
        self._world = world
        self._config = config
        self._period_s = 1.0 / config.sample_rate_Hz
        try:
            self._sensor = _JOINT_SENSOR[world.task.joint]
        except KeyError:
            raise ConfigError(
                "task", f"no reward sensor for joint {world.task.joint!r}; known: {sorted(_JOINT_SENSOR)}"
            ) from None
        led_id = int(mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_LIGHT, FINGER_LED))
        if led_id < 0:
            raise ConfigError("arm", f"the scene has no light {FINGER_LED!r} (the finger LED)")
        self._led_id = led_id
        rng = device_rng(world, name)
        fault_rng, jitter_rng = rng.spawn(2)
        self._faults = FaultInjector(world.config.faults, name, fault_rng, allowed_kinds=BOARD_FAULT_KINDS)
        self._jitter_rng = jitter_rng
        self._debouncer = BreakerDebouncer(max(1, round(BREAKER_DEBOUNCE_S * config.sample_rate_Hz)))
        self._connected = False
        self._pending_samples: DelayLine[_Taken] = DelayLine()
        self._pending_edges: DelayLine[LedEdge] = DelayLine()
        self._latest: _Taken | None = None
        self._edges: list[LedEdge] = []
        self._b_connect_s = 0.0
        self._slot = 0
        self._sample_seq = 0
        self._edge_seq = 0
        self._pattern: LedPattern | None = None
        self._halves: Iterator[float] | None = None
        # Scheduled edges not yet applied, (board time [s], on), oldest first; never empty
        # while a pattern runs.
        self._schedule: deque[tuple[float, bool]] = deque()
        self._schedule_tail = (0.0, False)  # the last edge drawn
        # Physical switches of the light, (world time [s], on), oldest first.
        self._light_log: deque[tuple[float, bool]] = deque(maxlen=_LIGHT_LOG_LEN)
        self.counters: dict[str, int] = dict.fromkeys(
            ("samples", "dropped", "late", "edges", "edges_dropped", "disconnected", "stale_reads"), 0
        )

    # -- clocks -----------------------------------------------------------------------------
    def _board_time_s(self, world_time_s: float) -> float:
        c = self._config
        return world_time_s * (1.0 + c.clock_drift_ppm * 1e-6) + c.clock_offset_s

    @property
    def default_led_pattern(self) -> LedPattern:
        """The LED pattern of the board config (period, duty, pseudo-random)."""
        c = self._config
        return LedPattern(period_s=c.led_period_s, duty=c.led_duty, pseudo_random=c.led_pseudo_random)

    @property
    def led_pattern(self) -> LedPattern | None:
        """The pattern the LED is blinking with, or None when it is off."""
        return self._pattern

    @property
    def led_on(self) -> bool:
        """Whether the finger LED is lit in the world now."""
        return bool(self._world.model.light_active[self._led_id])

    # -- lifecycle --------------------------------------------------------------------------
    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        """Start sampling on the world's ticks with the LED off (no-op if connected)."""
        if self._connected:
            return
        self._pending_samples.clear()
        self._pending_edges.clear()
        self._latest = None
        self._edges.clear()
        self._debouncer.reset()
        self._b_connect_s = self._board_time_s(self._world.clock.now())
        self._slot = 0
        self._sample_seq = 0
        self._edge_seq = 0
        self._pattern = None
        self._halves = None
        self._schedule.clear()
        self._set_light(False)
        self._world.add_tick_hook(self._on_tick)
        _BOARDS[self._world] = self
        self._connected = True

    def close(self) -> None:
        """Stop sampling and switch the LED off. Idempotent."""
        if not self._connected:
            return
        self._world.remove_tick_hook(self._on_tick)
        if _BOARDS.get(self._world) is self:
            del _BOARDS[self._world]
        self._pattern = None
        self._halves = None
        self._schedule.clear()
        self._set_light(False)
        self._pending_samples.clear()
        self._pending_edges.clear()
        self._connected = False

    def health(self) -> Health:
        counters = dict(self.counters)
        if not self._connected:
            return Health(connected=False, ok=False, detail="closed", counters=counters)
        now = self._world.clock.now()
        if self._faults.disconnected(now):
            return Health(connected=False, ok=False, detail="link down (injected disconnect)", counters=counters)
        if self._latest is None:
            return Health(connected=True, ok=True, detail="waiting for the first sample", counters=counters)
        age_s = now - self._latest.taken_host_s
        if age_s > 3.0 * self._period_s:
            return Health(
                connected=True, ok=False, detail=f"newest sample is {age_s * 1e3:.1f} ms old", counters=counters
            )
        return Health(connected=True, ok=True, detail="streaming", counters=counters)

    @requires_connection
    def info(self) -> BoardInfo:
        self._check_link()
        return BoardInfo(
            firmware_version=FIRMWARE_VERSION, protocol_version=PROTOCOL_VERSION, board_id=f"sim-{self.name}"
        )

    @property
    def sample_period_s(self) -> float:
        return self._period_s

    # -- reward sensors ---------------------------------------------------------------------
    @requires_connection
    def latest_reward(self) -> RewardSample | None:
        self._check_link()
        return None if self._latest is None else self._latest.sample

    @requires_connection
    def read_reward(self, max_age_s: float | None = None) -> RewardSample:
        """The newest sample; StaleDataError if taken more than ``max_age_s`` [s] ago (default
        three sample periods) on the host clock, or if there is none yet."""
        limit_s = 3.0 * self._period_s if max_age_s is None else max_age_s
        if not limit_s > 0.0:
            raise InvalidArgumentError(f"max_age_s must be > 0, got {max_age_s}")
        self._check_link()
        taken = self._latest
        age_s = math.inf if taken is None else self._world.clock.now() - taken.taken_host_s
        if taken is None or age_s > limit_s:
            self.counters["stale_reads"] += 1
            raise StaleDataError(self.name, age_s, limit_s)
        return taken.sample

    # -- LED --------------------------------------------------------------------------------
    @requires_connection
    def set_led_pattern(self, pattern: LedPattern | None) -> None:
        """Start ``pattern`` now (LED on first), or switch the LED off with ``None``."""
        self._check_link()
        now = self._world.clock.now()
        if pattern is None:
            self._pattern = None
            self._halves = None
            self._schedule.clear()
            self._switch_led(False, now)
            return
        _check_pattern(pattern)
        self._pattern = pattern
        self._halves = self._jittered(led_half_periods_s(pattern))
        self._schedule.clear()
        self._schedule_tail = (self._board_time_s(now), True)
        self._schedule.append(self._schedule_tail)
        self._advance_led(now)

    @requires_connection
    def led_edges(self) -> list[LedEdge]:
        self._check_link()
        edges, self._edges = self._edges, []
        return sorted(edges, key=lambda edge: edge.seq)

    # -- internals --------------------------------------------------------------------------
    def _check_link(self) -> None:
        if self._faults.disconnected(self._world.clock.now()):
            raise DeviceDisconnectedError(f"{self.name}: sensor-board link is down")

    def _set_light(self, on: bool) -> None:
        if self.led_on != on or not self._light_log:
            self._light_log.append((self._world.clock.now(), on))
        self._world.model.light_active[self._led_id] = 1 if on else 0

    def _jittered(self, halves: Iterator[float]) -> Iterator[float]:
        """``halves`` each times ``1 + U(-f, f)``, ``f = led_jitter_frac`` (unchanged if 0)."""
        frac = self._config.led_jitter_frac
        for half_s in halves:
            yield half_s * (1.0 + self._jitter_rng.uniform(-frac, frac)) if frac > 0.0 else half_s

    def _extend_schedule(self, board_until_s: float) -> None:
        """Draw scheduled edges until the last one is after ``board_until_s`` [board s]."""
        if self._halves is None:
            return
        while self._schedule_tail[0] <= board_until_s:
            last_b_s, last_on = self._schedule_tail
            self._schedule_tail = (last_b_s + next(self._halves), not last_on)
            self._schedule.append(self._schedule_tail)

    def _apply_time_s(self, board_edge_s: float) -> float:
        """World time [s] of the control tick at which a scheduled edge at ``board_edge_s``
        is applied: the first tick whose board time reaches it (as :meth:`_advance_led`)."""
        tick_s = self._world.clock.tick_s
        c = self._config
        world_s = (board_edge_s - _TIME_EPS_S - c.clock_offset_s) / (1.0 + c.clock_drift_ppm * 1e-6)
        n = max(0, math.ceil(world_s / tick_s))
        while self._board_time_s(n * tick_s) + _TIME_EPS_S < board_edge_s:
            n += 1
        while n > 0 and self._board_time_s((n - 1) * tick_s) + _TIME_EPS_S >= board_edge_s:
            n -= 1
        return n * tick_s

    def led_on_fraction(self, t0_s: float, t1_s: float) -> float:
        """Fraction in [0, 1] of the world-time interval ``[t0_s, t1_s]`` [s] during which the
        LED is lit: its recorded switches plus the scheduled ones still to come (at the
        ticks they will be applied). An empty interval gives the state at ``t0_s``."""
        switches = list(self._light_log)
        if self._halves is not None and self._connected:
            self._extend_schedule(self._board_time_s(t1_s) + 2.0 * self._world.clock.tick_s)
            now_s = self._world.clock.now()
            on = self.led_on
            for board_s, edge_on in self._schedule:
                w_s = self._apply_time_s(board_s)
                if w_s > t1_s:
                    break
                if edge_on != on:
                    switches.append((max(w_s, now_s), edge_on))
                    on = edge_on
        return lit_fraction(switches, t0_s, t1_s)

    def _switch_led(self, on: bool, now_s: float) -> None:
        """Set the LED and report the edge if it changed state."""
        if self.led_on == on:
            return
        self._set_light(on)
        edge = LedEdge(time=self._board_time_s(now_s), host_time=now_s, on=on, seq=self._edge_seq)
        self._edge_seq += 1
        self.counters["edges"] += 1
        delay_s = self._transmit(now_s, "edges_dropped")
        if delay_s is None:
            return
        if delay_s > 0.0:
            self.counters["late"] += 1
            self._pending_edges.push(edge, now_s + delay_s)
        else:
            self._edges.append(edge)

    def _advance_led(self, now_s: float) -> None:
        """Apply every scheduled edge due by the board time of ``now_s``."""
        if self._halves is None:
            return
        board_now_s = self._board_time_s(now_s)
        self._extend_schedule(board_now_s + _TIME_EPS_S)
        while self._schedule[0][0] <= board_now_s + _TIME_EPS_S:
            self._switch_led(self._schedule.popleft()[1], now_s)

    def _transmit(self, now_s: float, drop_counter: str) -> float | None:
        """Fate of one report sent at ``now_s``: None if lost, else its extra delay in [s]."""
        if self._faults.disconnected(now_s):
            self.counters["disconnected"] += 1
            return None
        if self._faults.drops(now_s):
            self.counters[drop_counter] += 1
            return None
        return self._faults.delay_s(now_s)

    def _on_tick(self) -> None:
        now = self._world.clock.now()
        for taken in self._pending_samples.pop_due(now):
            self._deliver_sample(taken, now)
        for edge in self._pending_edges.pop_due(now):
            self._edges.append(dataclasses.replace(edge, host_time=now))
        self._advance_led(now)
        board_now_s = self._board_time_s(now)
        if board_now_s + _TIME_EPS_S < self._b_connect_s + self._slot * self._period_s:
            return
        # Next due slot strictly after now, on the board clock.
        self._slot = math.floor((board_now_s + _TIME_EPS_S - self._b_connect_s) / self._period_s) + 1
        self._take_sample(now, board_now_s)

    def _take_sample(self, now_s: float, board_now_s: float) -> None:
        angle_rad = self._world.object_angle_rad()
        volts = (BREAKER_ON_VOLTS if angle_rad > 0.0 else 0.0) if self._sensor == "breaker" else 0.0
        sample = RewardSample(
            time=board_now_s,
            host_time=now_s,
            seq=self._sample_seq,
            cap_angle_rad=angle_rad if self._sensor == "cap" else 0.0,
            dial_angle_rad=angle_rad if self._sensor == "dial" else 0.0,
            breaker_volts=volts,
            breaker_on=self._debouncer.update(volts),
        )
        self._sample_seq += 1
        taken = _Taken(sample=sample, taken_host_s=now_s)
        delay_s = self._transmit(now_s, "dropped")
        if delay_s is None:
            return
        if delay_s > 0.0:
            self.counters["late"] += 1
            self._pending_samples.push(taken, now_s + delay_s)
        else:
            self._deliver_sample(taken, now_s)

    def _deliver_sample(self, taken: _Taken, host_time_s: float) -> None:
        if self._latest is not None and taken.sample.seq <= self._latest.sample.seq:
            return  # overtaken by a newer sample: keep the newest
        sample = dataclasses.replace(taken.sample, host_time=host_time_s)
        self._latest = _Taken(sample=sample, taken_host_s=taken.taken_host_s)
        self.counters["samples"] += 1


_BOARDS: weakref.WeakKeyDictionary[SimWorld, MockSensorBoard] = weakref.WeakKeyDictionary()
"""The connected board of each world (the one that drives its finger LED)."""


def led_on_fraction(world: SimWorld, t0_s: float, t1_s: float) -> float:
    """Fraction in [0, 1] of the world-time interval ``[t0_s, t1_s]`` [s] during which the
    finger LED of ``world`` is lit: from its connected board if there is one, else the MJCF
    light's current state (constant)."""
    board = _BOARDS.get(world)
    if board is not None:
        return board.led_on_fraction(t0_s, t1_s)
    led_id = int(mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_LIGHT, FINGER_LED))
    return float(led_id >= 0 and bool(world.model.light_active[led_id]))
