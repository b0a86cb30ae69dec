"""The hand-set hand-over rule (the state blend's imitation teacher), on synthetic s_t."""

from __future__ import annotations

import numpy as np
import pytest

from pbhw.errors import ConfigError, PbhwError
from pbhw.policy.handover_rule import HandoverRule, HandoverRuleConfig
from pbhw.sensing.blending_state import BlendingState, Entry

DT = 0.01


def _state(t_s: float, dn_m: float | None, contact_x: float = 1.0) -> BlendingState:
    s = BlendingState(t_s, phases=np.array([1.0, 1.0, contact_x, 1.0]))
    if dn_m is not None:
        s.entries["d_n"] = Entry(np.array([0.0, 0.0, -dn_m]), 0.0, True)
    return s


def _run(rule: HandoverRule, dn_of_t, t_end_s: float, contact_x_of_t=lambda t: 1.0):  # type: ignore[no-untyped-def]
    out = []
    for k in range(round(t_end_s / DT)):
        t = k * DT
        out.append(rule.ratios(t, _state(t, dn_of_t(t), contact_x_of_t(t))))
    return np.array(out)


def test_each_hand_over_waits_for_what_the_state_shows() -> None:
    cfg = HandoverRuleConfig()
    rule = HandoverRule(cfg)
    # d^n closes at 10 cm/s from 25 cm down to 2 cm, then holds: reach hands over at 16 cm
    # (0.9 s); adjust may not hand over while d^n still closes fast, only once it has settled
    # (at 2 cm from 2.3 s on, so after a window there), and then contact's phase decides.
    dn = lambda t: max(0.02, 0.25 - 0.1 * t)  # noqa: E731
    x_contact = lambda t: 1.0 if t < 2.6 else 0.85  # noqa: E731
    ratios = _run(rule, dn, 3.5, x_contact)
    t_reach, t_adjust, t_contact = rule.switch_times_s
    assert t_reach == pytest.approx(0.9 + DT, abs=1.5 * DT)  # first step with d^n < 16 cm
    assert 2.3 + 0.5 * cfg.window_s <= t_adjust <= 2.3 + cfg.window_s + 2 * DT
    assert t_contact == pytest.approx(2.6, abs=1.5 * DT)
    np.testing.assert_allclose(ratios.sum(axis=1), 1.0, atol=1e-12)
    assert np.all(ratios >= 0.0)
    # The blend ramps: 0.1 s after a hand-over (time constant 0.1 s, 100 Hz) the new skill holds
    # 1 − 0.9^10 of it, and the skill is alone before the first hand-over and at the end.
    k = round(t_reach / DT) + 10
    assert ratios[k, 1] == pytest.approx(1 - 0.9**11, abs=1e-9)
    np.testing.assert_allclose(ratios[0], [1, 0, 0, 0])
    assert ratios[-1, 3] > 0.999


def test_adjust_holds_while_closing_or_too_early_and_a_lost_target_hands_nothing_over() -> None:
    # Already 3 cm away and still: adjust starts at once, but hands over only min_adjust_s in.
    rule = HandoverRule(HandoverRuleConfig(min_adjust_s=0.5))
    _run(rule, lambda t: 0.03, 1.0)
    assert rule.switch_times_s[0] == 0.0
    assert rule.switch_times_s[1] == pytest.approx(0.5, abs=1.5 * DT)
    # Closing at 5 cm/s below 4 cm (above the 3 cm/s settle speed): no hand-over.
    rule = HandoverRule()
    _run(rule, lambda t: max(0.001, 0.039 - 0.05 * t), 0.7)
    assert len(rule.switch_times_s) == 1
    # d^n never seen: reach runs on.
    rule = HandoverRule()
    ratios = _run(rule, lambda t: None, 1.0)
    assert rule.switch_times_s == [] and np.all(ratios[:, 0] == 1.0)
    # A new episode starts from reach again.
    rule.reset()
    assert rule.skill == 0 and rule.switch_times_s == []


def test_reach_hands_over_where_it_settles_far_from_the_near_part() -> None:
    # d^n seen at 21 cm and still (the dial's fin below where reach ends): reach hands over
    # min_reach_s in, not before; still closing at 5 cm/s from 30 cm (above the settle speed)
    # it waits for 16 cm (2.8 s) however long reach has run.
    cfg = HandoverRuleConfig()
    rule = HandoverRule(cfg)
    _run(rule, lambda t: 0.21, 2.0)
    assert rule.switch_times_s[0] == pytest.approx(cfg.min_reach_s, abs=1.5 * DT)
    rule = HandoverRule(cfg)
    _run(rule, lambda t: 0.30 - 0.05 * t, 3.0)
    assert rule.switch_times_s[0] == pytest.approx(2.8, abs=2 * DT)
    with pytest.raises(ConfigError, match=r"rule\.min_reach_s.*\[0, 10\]"):
        HandoverRuleConfig(min_reach_s=-1.0)


def test_bad_thresholds_name_the_field_and_the_state_is_required() -> None:
    with pytest.raises(ConfigError, match=r"train\.blend-state\.rule\.reach_dn_m.*\(0, 1\.0\]"):
        HandoverRuleConfig(reach_dn_m=0.0)
    with pytest.raises(ConfigError, match=r"rule\.contact_phase"):
        HandoverRuleConfig(contact_phase=1.5)
    with pytest.raises(ConfigError, match=r"rule\.adjust_dn_m.*below reach_dn_m"):
        HandoverRuleConfig(reach_dn_m=0.05, adjust_dn_m=0.06)
    with pytest.raises(ConfigError, match=r"rule\.min_adjust_s"):
        HandoverRuleConfig(min_adjust_s=float("nan"))
    with pytest.raises(PbhwError, match="BlendingState"):
        HandoverRule().ratios(0.0, np.zeros(3))
