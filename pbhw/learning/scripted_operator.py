"""The sim's stand-in for the person who demonstrates (paper section III-E):
:class:`ScriptedOperator` tracks minimum-jerk phases (reach, adjust, contact, the final skill's
press, retract) with seeded human-like :class:`Variation` through the OSC; how the final skill
is worked on each task is its :class:`PressScript` (:data:`PRESS_SCRIPTS`, :func:`press_point`).
The recording loop that drives it: :func:`pbhw.learning.demonstrator.record_demonstration`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pbhw.control.trajectory import min_jerk_profile
from pbhw.errors import ConfigError
from pbhw.learning.demonstration_operator import NO_SKILL, OperatorCommand, Tick
from pbhw.rig import Rig
from pbhw.samples import FloatArray
from pbhw.tasks import task_skills


def _bump(s: float) -> tuple[float, float, float]:
    """64 s³(1 − s)³ (peak 1 at s = ½; zero value, slope and curvature at both ends) and its
    derivatives with respect to s."""
    if s <= 0.0 or s >= 1.0:
        return 0.0, 0.0, 0.0
    u = 1.0 - s
    return 64.0 * s**3 * u**3, 192.0 * s**2 * u**2 * (u - s), 384.0 * s * u * (u * u - 3.0 * s * u + s * s)


@dataclass(frozen=True)
class Segment:
    """A minimum-jerk move p0 → p1 over ``duration_s`` [s] with a bow of ``via_m`` (3,) [m]
    at its middle (a smooth via-point), followed by a pause of ``pause_s`` [s] at p1."""

    p0: FloatArray
    p1: FloatArray
    duration_s: float
    via_m: FloatArray
    pause_s: float = 0.0

    @property
    def total_s(self) -> float:
        return self.duration_s + self.pause_s

    def at(self, t_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Reference position [m], velocity [m/s], acceleration [m/s²] at ``t_s`` into it."""
        T = self.duration_s
        s = min(max(t_s / T, 0.0), 1.0)
        m, dm, ddm = min_jerk_profile(s)
        b, db, ddb = _bump(s)
        d = self.p1 - self.p0
        return (
            self.p0 + m * d + b * self.via_m,
            (dm * d + db * self.via_m) / T,
            (ddm * d + ddb * self.via_m) / T**2,
        )


@dataclass(frozen=True)
class PressScript:
    """How the final skill is worked on one task (press point relative to its contact site).

    Attributes:
        press_offset_m: Press point minus the task's contact site (3,) [m], base frame.
        depth_m: Range of the press travel from the first contact along ``press_dir`` [m].
        duration_s: Range of the press duration [s].
        press_dir: Unit direction of the press (3,), base frame: straight down, or for the
            dial down and towards its shaft, so that the finger stays on the turning fin.
        release_progress: Reward progress at which the press stops and the finger lifts
            (cap: past the snap-open point, so the lid flips open once the finger is clear).
        max_hold_s: Longest wait at full depth for release [s].
        retract_m: Lift after release (3,) [m] (clear of the cap lid's sweep, so it flips fully
            open; off the dial fin's tip outwards, so it is not dragged back).
        retract_s: Duration of the lift [s].
        settle_s: Wait after the lift before the demonstration ends [s] (success must hold).
    """

    press_offset_m: tuple[float, float, float]
    depth_m: tuple[float, float]
    duration_s: tuple[float, float]
    release_progress: float
    press_dir: tuple[float, float, float] = (0.0, 0.0, -1.0)
    release_hold_s: float = 0.05
    max_hold_s: float = 1.5
    retract_m: tuple[float, float, float] = (0.0, 0.0, 0.04)
    retract_s: float = 0.6
    settle_s: float = 0.4

    def __post_init__(self) -> None:
        if abs(float(np.linalg.norm(self.press_dir)) - 1.0) > 1e-9:
            raise ConfigError("press_script.press_dir", f"must be a unit vector, got {self.press_dir}")


PRESS_SCRIPTS: dict[str, PressScript] = {
    # Push tab: press ~1.5-2 cm; the lid snaps open past ~55 deg.
    "open_cap": PressScript(
        (0.0, 0.0, 0.0), (0.018, 0.022), (1.0, 1.4), math.radians(65.0), retract_m=(0.0, 0.0, 0.08), retract_s=0.5
    ),
    # Dial fin: touched where open_cap's transferred reach / adjust / contact put the finger
    # (measured with the shipped open_cap skills: in the time blend's chain 42.5-43.4 mm from
    # the shaft and 7.1-8.2 mm off the fin's centre line towards the panel over six starts; in
    # baseline 1's, seed 7, 43.6 mm and 5 mm), as a person would demonstrate
    # the new final skill on the bench: run the reused skills to the touch, then guide the arm.
    # Fitted on presses from the fin's centre 40 mm out, the contact pixel it meets in the
    # transferred chain lay outside its demonstrations and it stalled at 59 deg (0/8). The press
    # goes down and towards the shaft (a straight-down one slides off the fin's end at ~55 deg)
    # until the finger body meets the knob at 72-83 deg; the release angle is past that, so the
    # operator holds there and the demonstration ends at the end of the hold.
    "turn_dial": PressScript(
        (0.0076, -0.0084, 0.0),
        (0.05, 0.056),
        (1.4, 1.8),
        math.radians(85.0),
        press_dir=(0.0, 0.6, -0.8),
        retract_m=(0.0, -0.03, 0.03),
    ),
    # Breaker rocker front end: press down until it latches on.
    "turn_breaker": PressScript((0.0, 0.0, 0.0), (0.014, 0.018), (0.8, 1.1), 0.5),
}


@dataclass(frozen=True)
class Variation:
    """Human-like variation of the scripted operator (ranges are sampled uniformly per demo).

    Lengths in [m], times in [s], speeds in [m/s], forces in [N], gains in [1/s²] and [1/s].

    The hover point (where reach ends and adjust starts) varies widely, 5.5–14 cm above the
    press point and ±2.5 cm laterally, as a person's does: adjust then learns to come in from
    anywhere around its target, which is what a transferred chain needs (the reach's offset from
    the far target learnt on the cap ends 13 cm above and 3 cm aside the dial's fin). A narrower
    variation left adjust to extrapolate from such a start (figures: docs/experiments.md).
    """

    hover_height_m: tuple[float, float] = (0.055, 0.14)
    hover_lateral_err_m: float = 0.025
    adjust_height_m: tuple[float, float] = (0.013, 0.017)
    adjust_lateral_err_m: float = 0.001
    reach_duration_s: tuple[float, float] = (1.6, 2.4)
    adjust_duration_s: tuple[float, float] = (1.0, 1.5)
    via_reach_m: float = 0.03
    via_adjust_m: float = 0.004
    pause_s: tuple[float, float] = (0.1, 0.35)
    contact_speed_m_s: tuple[float, float] = (0.02, 0.03)
    contact_force_N: tuple[float, float] = (2.5, 3.5)
    contact_timeout_s: float = 3.0
    tremor_m: float = 0.0005
    kp_per_s2: float = 225.0
    kd_per_s: float = 30.0


class ScriptedOperator:
    """The sim's stand-in for the person: reach, adjust, contact, press, retract (see the
    module docstring), every random choice from ``rng``.

    Args:
        task: The task.
        start_m: End-effector position at the start (3,) [m].
        press_point_m: Where the finger presses the part (3,) [m] (the contact site plus the
            task's :class:`PressScript` offset).
        rng: Random generator of this demonstration.
        variation: Ranges of the variation.
    """

    def __init__(
        self,
        task: str,
        start_m: FloatArray,
        press_point_m: FloatArray,
        rng: np.random.Generator,
        variation: Variation | None = None,
    ) -> None:
        self.task = task
        self.skills = task_skills(task)
        self.var = v = variation or Variation()
        self.script = PRESS_SCRIPTS[task]
        self.rng = rng
        u = rng.uniform
        down = np.array([0.0, 0.0, 1.0])
        lateral = np.array([1.0, 1.0, 0.0])
        self.press_point = np.asarray(press_point_m, dtype=float)
        hover = (
            self.press_point + down * u(*v.hover_height_m) + lateral * rng.uniform(-1.0, 1.0, 3) * v.hover_lateral_err_m
        )
        above = (
            self.press_point
            + down * u(*v.adjust_height_m)
            + lateral * rng.uniform(-1.0, 1.0, 3) * v.adjust_lateral_err_m
        )
        self.reach = Segment(
            np.asarray(start_m, dtype=float), hover, u(*v.reach_duration_s),
            rng.normal(0.0, v.via_reach_m, 3) * np.array([1.0, 1.0, 0.5]), u(*v.pause_s),
        )  # fmt: skip
        self.adjust = Segment(hover, above, u(*v.adjust_duration_s), rng.normal(0.0, v.via_adjust_m, 3), u(*v.pause_s))
        self.contact_speed = u(*v.contact_speed_m_s)
        self.contact_force = u(*v.contact_force_N)
        self.press_depth = u(*self.script.depth_m)
        self.press_duration = u(*self.script.duration_s)
        # Tremor: three smooth sinusoids per axis, 1-4 Hz, total amplitude ~tremor_m.
        self._tremor_f = rng.uniform(1.0, 4.0, (3, 3))
        self._tremor_phase = rng.uniform(0.0, 2 * np.pi, (3, 3))
        self._tremor_amp = v.tremor_m / 3.0
        self.phase = "reach"
        self._t_phase = 0.0
        self._contact_ref: FloatArray | None = None
        self._press: Segment | None = None
        self._retract: Segment | None = None
        self._frozen: FloatArray | None = None
        self._released: float | None = None
        self._ref_p = self.reach.p0.copy()
        self.timed_out = False

    def _tremor(self, t: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        w = 2 * np.pi * self._tremor_f
        arg = w * t + self._tremor_phase
        a = self._tremor_amp
        return (
            a * np.sin(arg).sum(axis=1),
            a * (w * np.cos(arg)).sum(axis=1),
            -a * (w**2 * np.sin(arg)).sum(axis=1),
        )

    def _enter(self, phase: str, t: float) -> None:
        self.phase = phase
        self._t_phase = t

    def _pd(self, tick: Tick, ref: tuple[FloatArray, FloatArray, FloatArray]) -> FloatArray:
        p, v, a = ref
        tp, tv, ta = self._tremor(tick.t_s)
        self._ref_p = p
        return np.asarray(a + ta + self.var.kp_per_s2 * (p + tp - tick.p_m) + self.var.kd_per_s * (v + tv - tick.v_m_s))

    def command(self, tick: Tick) -> OperatorCommand:
        t = tick.t_s
        tau = t - self._t_phase
        idx = {name: i for i, name in enumerate(self.skills)}
        final = self.skills[-1]
        if self.phase == "reach":
            if tau >= self.reach.total_s:
                self._enter("adjust", t)
                return self.command(tick)
            return OperatorCommand(self._pd(tick, self.reach.at(tau)), idx["reach"])
        if self.phase == "adjust":
            if tau >= self.adjust.total_s:
                self._enter("contact", t)
                return self.command(tick)
            return OperatorCommand(self._pd(tick, self.adjust.at(tau)), idx["adjust"])
        if self.phase == "contact":
            return self._contact(tick, tau, idx["contact"], final)
        if self.phase == final:
            return self._press_phase(tick, tau, idx[final])
        assert self._retract is not None
        done = tau >= self._retract.total_s + self.script.settle_s
        return OperatorCommand(self._pd(tick, self._retract.at(tau)), NO_SKILL, done)

    def _contact(self, tick: Tick, tau: float, skill: int, final: str) -> OperatorCommand:
        """The contact phase, ``tau`` [s] into it: descend until the sensed |f_c| reaches the
        chosen contact force (then the final skill's press starts), or time out."""
        f = tick.features["f_c"]
        if f.valid and float(np.linalg.norm(f.value)) >= self.contact_force:
            # Touch: the press starts from the reference where it is.
            start = self._ref_p.copy()
            self._press = Segment(
                start, start + self.press_depth * np.asarray(self.script.press_dir), self.press_duration,
                np.zeros(3), self.script.max_hold_s,
            )  # fmt: skip
            self._enter(final, tick.t_s)
            return self.command(tick)
        if tau > self.var.contact_timeout_s:
            self.timed_out = True
            return OperatorCommand(self._pd(tick, (self._ref_p, np.zeros(3), np.zeros(3))), NO_SKILL, True)
        # Descend at the chosen speed, the speed ramped in over 0.2 s (no jerk).
        ramp, ramp_s = 0.2, min(tau / 0.2, 1.0)
        dist = self.contact_speed * (tau - ramp / 2.0) if tau >= ramp else self.contact_speed * tau**2 / (2 * ramp)
        p0 = self.adjust.p1
        ref = (
            p0 - np.array([0.0, 0.0, dist]),
            np.array([0.0, 0.0, -self.contact_speed * ramp_s]),
            np.array([0.0, 0.0, -self.contact_speed / ramp if tau < ramp else 0.0]),
        )
        return OperatorCommand(self._pd(tick, ref), skill)

    def _press_phase(self, tick: Tick, tau: float, skill: int) -> OperatorCommand:
        """The final skill, ``tau`` [s] into it: press along the script's direction until the
        reward progress passes the release point, hold there ``release_hold_s`` [s], then
        retract; or time out at the end of the press and its hold."""
        t = tick.t_s
        assert self._press is not None
        if self._released is None and tick.progress > self.script.release_progress:
            self._released = t
        if self._released is not None and t - self._released >= self.script.release_hold_s:
            start = self._ref_p.copy()
            up = np.array(self.script.retract_m)
            self._retract = Segment(start, start + up, self.script.retract_s, np.zeros(3))
            self._enter("retract", t)
            return self.command(tick)
        if tau >= self._press.total_s:
            self.timed_out = True
            return OperatorCommand(self._pd(tick, self._press.at(tau)), NO_SKILL, True)
        if self._frozen is None and self._released is not None:
            # Far enough: stop pushing further; lift after release_hold_s.
            self._frozen = self._ref_p.copy()
        if self._frozen is not None:
            return OperatorCommand(self._pd(tick, (self._frozen, np.zeros(3), np.zeros(3))), skill)
        return OperatorCommand(self._pd(tick, self._press.at(tau)), skill)


def press_point(rig: Rig) -> FloatArray:
    """Sim: the task's press point (its contact site plus the :class:`PressScript` offset) [m]."""
    from pbhw.sim.ground_truth import site_position_m

    assert rig.world is not None, "the press point from the scene needs the sim rig"
    site = site_position_m(rig.world, rig.world.task.contact_site)
    return np.asarray(site + np.array(PRESS_SCRIPTS[rig.config.task].press_offset_m))
