"""Collecting the LED calibration's frames: the finger LED blinking, a flat surface held at known
distances from the skin, and nothing near at all.

A **station** is one held placement: the surface at a distance from the skin (or nothing within
reach, for the noise floor), with the finger camera's frames taken while it is held. A
:class:`TargetStage` makes the placements:

* :class:`RobotStage` moves the finger, pointing straight down, to exact heights over a flat
  surface of known height (the table): through the operational-space controller and the safety
  layer (:func:`pbhw.cli.demo.reach_targets`), with the workspace floor lowered to just above that
  surface (:func:`surface_floor_config`). The distance of each station is measured on the arm's
  own state (forward kinematics of the fingertip, the centre of the skin's outer face), not
  assumed. The same on the bench (the surface height measured once) and in sim (the scripted
  robot; the table top is z = 0).
* :class:`OperatorStage`: the operator holds a flat target at each distance (spacer blocks),
  prompted; the nominal distances are used.

:func:`collect_stations` locks the camera's exposure, gain and white balance, starts the LED,
visits every station, and labels all frames LED-on / LED-off from the board's edge reports
(:func:`pbhw.sensing.led_sync.label_frames`). The board reporting no LED edges is a
:class:`~pbhw.errors.CalibrationError` ("the LED never blinked").
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from pbhw.control.reach import reach_targets
from pbhw.control.workspace import R_O_EE_DOWN
from pbhw.errors import CalibrationError
from pbhw.franka_constants import Q_READY_RAD
from pbhw.interfaces import ExposureSettings, LedPattern, RgbCamera, SensorBoard
from pbhw.rig import Rig
from pbhw.rig_config import RigConfig
from pbhw.samples import FloatArray, ImageSample, LedEdge, RobotState
from pbhw.sensing.led_sync import LabelledFrame, PhaseCheck, label_frames

FLOOR_CLEARANCE_M = 0.001
"""The lowered workspace floor's height above the calibration surface [m]."""
MAX_TILT_DEG = 1.0
"""Largest angle between the finger and straight down for the robot stage [deg]."""


def surface_floor_config(config: RigConfig, surface_z_m: float, clearance_m: float = FLOOR_CLEARANCE_M) -> RigConfig:
    """``config`` with the safety layer's workspace floor at ``clearance_m`` above a calibration
    surface at height ``surface_z_m`` [m] (the default floor keeps the fingertip 2 cm off the
    table; the LED calibration needs it closer, and no closer than this)."""
    lo = list(config.safety.workspace_min_m)
    lo[2] = surface_z_m + clearance_m
    return config.replace(safety=dataclasses.replace(config.safety, workspace_min_m=tuple(lo)))


@dataclass(frozen=True)
class Station:
    """One held placement and its frames.

    Attributes:
        nominal_m: Distance asked for [m] from the skin; None: nothing within reach.
        distance_m: Distance measured while held [m] (``inf`` with nothing near).
        purpose: ``"calibration"`` (chooses the threshold) or ``"validation"`` (held out).
        frames: The finger-camera frames taken while held.
    """

    nominal_m: float | None
    distance_m: float
    purpose: str
    frames: tuple[ImageSample, ...]

    @property
    def name(self) -> str:
        return "nothing near" if self.nominal_m is None else f"{self.distance_m * 1e3:.1f} mm"


@dataclass(frozen=True)
class StationRun:
    """Every station of one run and the LED labels of their frames.

    Attributes:
        stations: In the order visited.
        labels: The LED label of every frame, by ``seq``.
        phase: The brightness-phase check of the labels.
        edges: LED edge reports received.
        exposure: The camera settings locked for the run.
    """

    stations: tuple[Station, ...]
    labels: dict[int, LabelledFrame]
    phase: PhaseCheck
    edges: int
    exposure: ExposureSettings


@dataclass(frozen=True)
class StationPlan:
    """Where to hold the surface [m from the skin], and for how long.

    Attributes:
        calibration_m: Distances whose frames choose the threshold (None: nothing near).
        validation_m: Distances whose frames are held out to check it.
        hold_s: Frames are taken over this long at each station [s].
    """

    calibration_m: tuple[float | None, ...] = (None, 0.030, 0.020, 0.010, 0.0075, 0.005, 0.0025)
    validation_m: tuple[float | None, ...] = (0.025, 0.0085, 0.004)
    hold_s: float = 0.4

    def stations(self) -> list[tuple[float | None, str]]:
        return [(d, "calibration") for d in self.calibration_m] + [(d, "validation") for d in self.validation_m]


class FrameCollector:
    """Keeps every new finger-camera frame and every LED edge report; call :meth:`poll` often.

    Args:
        camera: The finger camera.
        board: The sensor board (its LED edges).
        on_frame: Called with each new frame (e.g. a sim ground-truth recorder).
    """

    def __init__(
        self, camera: RgbCamera, board: SensorBoard, on_frame: Callable[[ImageSample], None] | None = None
    ) -> None:
        self.camera = camera
        self.board = board
        self.on_frame = on_frame
        self.edges: list[LedEdge] = []
        self._frames: list[ImageSample] = []
        self._last_seq = -1

    def poll(self, keep: bool = True) -> None:
        """Take the newest frame (kept if ``keep``) and the edges reported since the last call."""
        self.edges.extend(self.board.led_edges())
        frame = self.camera.latest()
        if frame is None or frame.seq == self._last_seq:
            return
        self._last_seq = frame.seq
        if keep:
            self._frames.append(frame)
            if self.on_frame is not None:
                self.on_frame(frame)

    def take(self) -> tuple[ImageSample, ...]:
        """The frames kept since the previous call."""
        frames, self._frames = tuple(self._frames), []
        return frames


class TargetStage(Protocol):
    """Places the calibration surface."""

    def present(self, distance_m: float | None, hold_s: float, poll: Callable[[bool], None]) -> float:
        """Put the surface at ``distance_m`` [m] from the skin (None: nothing within reach),
        and call ``poll(keep)`` often until it has been held for ``hold_s`` [s] (``keep`` True
        once held); returns the distance [m] measured (``inf`` for None)."""
        ...


class RobotStage:
    """The robot holds the finger, pointing down, at heights over a flat surface (module doc).

    Args:
        rig: The connected rig (its config's workspace floor must allow the heights:
            :func:`surface_floor_config`).
        surface_z_m: Height of the surface in the base frame [m].
        spot_xy_m: (x, y) of the spot on the surface [m], clear of everything else.
        clear_m: Height over the surface for "nothing near" [m].
        speed_m_s: Average speed of the moves between stations [m/s].
        settle_s: Time held before frames count [s].
    """

    def __init__(
        self,
        rig: Rig,
        surface_z_m: float,
        spot_xy_m: Sequence[float],
        clear_m: float = 0.10,
        speed_m_s: float = 0.1,
        settle_s: float = 0.1,
    ) -> None:
        floor = rig.config.safety.workspace_min_m[2]
        if floor > surface_z_m + 0.002:
            raise CalibrationError(
                f"the safety workspace floor z = {floor:.3f} m keeps the finger more than 2 mm above the surface at "
                f"{surface_z_m:.3f} m; open the rig with surface_floor_config(config, {surface_z_m})"
            )
        self.rig = rig
        self.surface_z_m = surface_z_m
        self.spot_xy_m = np.asarray(spot_xy_m, dtype=float)
        self.clear_m = clear_m
        self.speed_m_s = speed_m_s
        self.settle_s = settle_s
        self._z_m: float | None = None
        self.interventions = 0

    def _check_pointing_down(self, state: RobotState) -> None:
        R = state.O_T_EE[:3, :3]
        tilt = math.degrees(math.acos(float(np.clip(np.dot(R[:, 2], R_O_EE_DOWN[:, 2]), -1.0, 1.0))))
        if tilt > MAX_TILT_DEG:
            raise CalibrationError(
                f"the finger is {tilt:.1f} deg from pointing straight down (limit {MAX_TILT_DEG} deg): the surface "
                "would not be parallel to the skin; jog the arm to point the finger down over the spot first"
            )

    def present(self, distance_m: float | None, hold_s: float, poll: Callable[[bool], None]) -> float:
        height = self.clear_m if distance_m is None else distance_m
        if height < FLOOR_CLEARANCE_M:
            raise CalibrationError(f"station at {height * 1e3:.1f} mm: below the {FLOOR_CLEARANCE_M * 1e3} mm floor")
        target: FloatArray = np.array([*self.spot_xy_m, self.surface_z_m + height])
        move_s = 1.0 if self._z_m is None else max(0.2, abs(target[2] - self._z_m) / self.speed_m_s)
        t_hold = move_s + self.settle_s
        t0: list[float] = []
        heights: list[float] = []

        def on_tick(state: RobotState) -> None:
            if not t0:
                t0.append(state.time)
                self._check_pointing_down(state)
            held = state.time - t0[0] >= t_hold
            if held:
                heights.append(float(state.O_T_EE[2, 3]) - self.surface_z_m)
            poll(held)

        result = reach_targets(self.rig, target[None, :], move_s=move_s, hold_s=self.settle_s + hold_s, on_tick=on_tick)
        self.interventions += result[0].interventions
        self._z_m = float(target[2])
        return math.inf if distance_m is None else float(np.mean(heights))


class OperatorStage:
    """The operator holds a flat target at each distance (prompted); nominal distances are used.

    Args:
        now_s: The rig's clock (seconds).
        ask: Shows a prompt, returns the answer (``q`` aborts).
    """

    def __init__(self, now_s: Callable[[], float], ask: Callable[[str], str] = input) -> None:
        self.now_s = now_s
        self.ask = ask

    def present(self, distance_m: float | None, hold_s: float, poll: Callable[[bool], None]) -> float:
        what = (
            "remove everything from within 10 cm of the finger"
            if distance_m is None
            else f"hold the flat target parallel to the skin, {distance_m * 1e3:.1f} mm from it, filling the view"
        )
        if self.ask(f"{what}; press Enter when held (q to abort): ").strip().lower() == "q":
            raise CalibrationError("LED calibration aborted by the operator; nothing was written")
        t_end = self.now_s() + hold_s
        while self.now_s() < t_end:
            poll(True)
            time.sleep(0.002)
        return math.inf if distance_m is None else distance_m


def collect_stations(
    camera: RgbCamera,
    board: SensorBoard,
    stage: TargetStage,
    plan: StationPlan,
    led_pattern: LedPattern,
    exposure: ExposureSettings | None = None,
    feedback: Callable[[str], None] | None = None,
    on_frame: Callable[[ImageSample], None] | None = None,
) -> StationRun:
    """Lock the exposure (``exposure``, default the camera's current settings), blink the LED,
    visit every station of ``plan`` and label the frames (module doc)."""
    settings = exposure or camera.exposure()
    camera.lock_exposure(dataclasses.replace(settings, locked=True))
    locked = camera.exposure()
    collector = FrameCollector(camera, board, on_frame)
    board.set_led_pattern(led_pattern)
    stations = []
    try:
        for i, (nominal, purpose) in enumerate(plan.stations()):
            distance = stage.present(nominal, plan.hold_s, lambda keep: collector.poll(keep))
            frames = collector.take()
            stations.append(Station(nominal, distance, purpose, frames))
            if feedback is not None:
                feedback(
                    f"station {i + 1}/{len(plan.stations())} ({purpose}): {stations[-1].name}, "
                    f"{len(frames)} frames, {len(collector.edges)} LED edges so far"
                )
    finally:
        board.set_led_pattern(None)
    if not collector.edges:
        raise CalibrationError(
            "the board reported no LED edges: the LED never blinked; check that the board is streaming and the LED "
            "is connected (and, on the bench, that its firmware runs the LED pattern)"
        )
    all_frames = [f for s in stations for f in s.frames]
    labelled, phase = label_frames(all_frames, collector.edges)
    return StationRun(tuple(stations), {lf.seq: lf for lf in labelled}, phase, len(collector.edges), locked)


def sim_start_over_spot(rig: Rig, spot_xy_m: Sequence[float], height_m: float, surface_z_m: float = 0.0) -> None:
    """Sim only: put the arm at rest with the finger pointing down ``height_m`` [m] over the
    spot (the scripted operator's starting pose; on the bench the operator jogs it there)."""
    if rig.world is None:
        raise CalibrationError("sim_start_over_spot needs the sim rig; on the bench jog the arm over the spot")
    p = np.array([*spot_xy_m, surface_z_m + height_m])
    rig.world.reset(rig.kinematics.inverse_kinematics(p, R_O_EE_DOWN, Q_READY_RAD, q_posture=Q_READY_RAD))


def sim_surface_z_m(rig: Rig) -> float:
    """Sim only: the table top's height [m] (the ``table`` box's upper face)."""
    if rig.world is None:
        raise CalibrationError("the surface height must be given on the bench (--surface-z-m)")
    g = rig.world.model.geom("table")
    return float(g.pos[2] + g.size[2])
