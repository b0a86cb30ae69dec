"""A hand-set state-dependent blending rule over the chain reach → adjust → contact → final:
an imitation teacher for the state blend (:func:`pbhw.learning.state_blend_training.train_state_blending`,
``pbhw train --method blend-state --teacher rule``; not the default, see
:attr:`pbhw.learning.state_blend_training.StateBlendConfig.teacher`).

Each skill hands over to the next on what s_t shows, not on the clock:

* reach → adjust once the near plane's distance |d^n| is below ``reach_dn_m``: the skill that
  servos on d^n takes over as soon as the near part is seen close by; or, at least
  ``min_reach_s`` into reach, once the near part is seen and |d^n| closes slower than
  ``settle_m_s``: reach has arrived where it goes, farther from the near part than
  ``reach_dn_m`` (the dial's fin stays 18–23 cm below where reach ends);
* adjust → contact once |d^n| is below ``adjust_dn_m`` and closes slower than ``settle_m_s``
  (over ``window_s``), at least ``min_adjust_s`` into adjust: adjust has converged, where a
  fixed schedule would wait out the rest of its demonstrated duration;
* contact → final once contact's canonical state x has run down to ``contact_phase``: contact
  brings the finger towards the object and the final skill presses on. It cannot hand over on
  the force: contact's DMP does not reach the touch within its demonstrated duration, so the
  final skill of every faster chain starts before the touch (see :class:`HandoverRuleConfig`).
  The breaker's press, started above the rocker this way, ends at a depth below the sensed
  rocker (its d^n target feature, :data:`pbhw.policy.skill_spec.TURN_BREAKER`).

The ratios move to the skill due with time constant ``ramp_s`` (per policy step), so a hand-over
is a short blend, not a jump in the commanded acceleration. The state is read raw (a lost d^n hands
nothing over).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pbhw.errors import ConfigError, PbhwError
from pbhw.policy.blending import BlendingStrategy
from pbhw.samples import FloatArray
from pbhw.sensing.blending_state import BlendingState, ClosingSpeed

__all__ = ["CHAIN", "HandoverRule", "HandoverRuleConfig"]

CHAIN = ("reach", "adjust", "contact", "final")


@dataclass(frozen=True)
class HandoverRuleConfig:
    """Thresholds of :class:`HandoverRule` (module docstring); SI units.

    ``min_reach_s`` is what lets reach end where the near part stays far (the dial's fin);
    ``contact_phase`` trades time for a smoother press. The defaults' figures on open_cap, the
    dial and the breaker, and the thresholds tried: docs/experiments.md, section "Training the
    shipped policies: what was tried".
    """

    reach_dn_m: float = 0.16
    adjust_dn_m: float = 0.04
    settle_m_s: float = 0.03
    window_s: float = 0.1
    min_adjust_s: float = 0.3
    min_reach_s: float = 1.0
    contact_phase: float = 0.9
    ramp_s: float = 0.1

    def __post_init__(self) -> None:
        for name, hi in (("reach_dn_m", 1.0), ("adjust_dn_m", 1.0), ("settle_m_s", 1.0), ("window_s", 2.0),
                         ("contact_phase", 1.0), ("ramp_s", 2.0)):  # fmt: skip
            v = getattr(self, name)
            if not 0.0 < v <= hi:
                raise ConfigError(f"train.blend-state.rule.{name}", f"must be in (0, {hi}], got {v}")
        for name in ("min_adjust_s", "min_reach_s"):
            v = getattr(self, name)
            if not 0.0 <= v <= 10.0:
                raise ConfigError(f"train.blend-state.rule.{name}", f"must be in [0, 10], got {v}")
        if self.adjust_dn_m >= self.reach_dn_m:
            raise ConfigError(
                "train.blend-state.rule.adjust_dn_m",
                f"must be below reach_dn_m ({self.reach_dn_m}), got {self.adjust_dn_m}",
            )


class HandoverRule(BlendingStrategy):
    """The rule (module docstring) over the four skills of :data:`CHAIN`, in that order."""

    def __init__(self, cfg: HandoverRuleConfig | None = None) -> None:
        self.cfg = cfg or HandoverRuleConfig()
        self.reset()

    uses_phases = True

    @property
    def n_primitives(self) -> int:
        return len(CHAIN)

    def reset(self) -> None:
        self.skill = 0
        self.switch_times_s: list[float] = []
        self._ratios: FloatArray = np.eye(len(CHAIN))[0]
        self._t_prev: float | None = None
        self._since_s = 0.0
        self._closing = ClosingSpeed(self.cfg.window_s)

    def _due(self, t_s: float, state: BlendingState) -> int:
        cfg, dn = self.cfg, state["d_n"]
        dn_m = float(np.linalg.norm(dn.value)) if dn.valid else None
        speed = self._closing(t_s, dn_m)  # over window_s; unknown: not settled
        closing = float("inf") if speed is None else speed
        if self.skill == 0 and dn_m is not None and (
            dn_m < cfg.reach_dn_m or (closing < cfg.settle_m_s and t_s - self._since_s >= cfg.min_reach_s)
        ):
            return 1
        if (self.skill == 1 and dn_m is not None and dn_m < cfg.adjust_dn_m and closing < cfg.settle_m_s
                and t_s - self._since_s >= cfg.min_adjust_s):  # fmt: skip
            return 2
        if self.skill == 2 and state.phases is not None and float(state.phases[2]) < cfg.contact_phase:
            return 3
        return self.skill

    def ratios(self, t_s: float, state: BlendingState | FloatArray | None = None) -> FloatArray:
        if not isinstance(state, BlendingState):
            raise PbhwError("the hand-over rule needs the BlendingState s_t")
        due = self._due(t_s, state)
        if due != self.skill:
            self.skill, self._since_s = due, t_s
            self.switch_times_s.append(t_s)
            self._closing.reset()
        dt = 0.0 if self._t_prev is None else max(0.0, t_s - self._t_prev)
        self._t_prev = t_s
        a = min(1.0, dt / self.cfg.ramp_s)
        self._ratios = (1.0 - a) * self._ratios + a * np.eye(len(CHAIN))[self.skill]
        out: FloatArray = self._ratios / self._ratios.sum()
        return out
