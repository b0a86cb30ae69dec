"""Sensor-fed DMP (pbhw.policy.dmp): regression reproduces demonstrations, goal, boundedness, features."""

from __future__ import annotations

import numpy as np
import pytest

from pbhw.control.trajectory import min_jerk_basis
from pbhw.errors import ConfigError
from pbhw.policy.demonstration import Demonstration
from pbhw.policy.dmp import ATTRACTOR_GAIN, DMP, DMPState
from pbhw.policy.feature_hold import FeatureHold
from pbhw.policy.skill_spec import CONTACT, REACH, SKILLS, TURN_BREAKER, Skill
from pbhw.samples import FloatArray
from pbhw.sensing.blending_state import SIZES, BlendingState, Entry

DT = 0.01
HOME = np.array([0.4, 0.0, 0.5])
OBJ = np.array([0.6, 0.1, 0.1])
PREGRASP = np.array([0.0, 0.0, 0.1])  # the reach stops 10 cm above the object


def bbox(d: FloatArray, size: float = 1.0) -> FloatArray:
    """A wrist camera looking down: object box (cx, cy, w, h) [px] from d = g_obj − p_ee [m]."""
    z = np.maximum(-d[..., 2], 0.05)
    f = 400.0
    return np.stack([320 + f * d[..., 0] / z, 240 + f * d[..., 1] / z, f * 0.06 * size / z, f * 0.08 * size / z], -1)


def reach_demo(
    rng: np.random.Generator, start: FloatArray | None = None, obj0: FloatArray = OBJ, pregrasp: FloatArray = PREGRASP
) -> Demonstration:
    """Human-like reach to above the object: start ±10 cm around home, object ±3 cm, duration
    90 ± 1 % of T (no feature carries the pace: ±5 % gives 0.5–1.6 % RMSE open loop), a bow
    of 10 % of the move (lateral, the same habit every time), object size
    ±10 %; then rests. Features d^f and b^f vary along it."""
    T = REACH.duration_s
    Td = T * rng.uniform(0.89, 0.91)
    y0 = HOME + rng.uniform(-0.1, 0.1, 3) if start is None else start
    obj = obj0 + rng.uniform(-0.03, 0.03, 3) * np.array([1.0, 1.0, 0.0])
    t = np.arange(0.0, 1.4 * T + 1e-9, DT)
    s = np.clip(t / Td, 0.0, 1.0)
    move = obj + pregrasp - y0
    side = np.cross(move, [0.0, 0.0, 1.0])
    y = y0 + move * min_jerk_basis(s)[:, None] + 0.1 * side * (np.sin(np.pi * s) ** 2)[:, None]
    d = obj - y
    return Demonstration(DT, y, {"d_f": d, "b_f": bbox(d, rng.uniform(0.9, 1.1))})


def press_demo(rng: np.random.Generator) -> Demonstration:
    """Press 3 cm down, in contact after 2 cm, onto a surface whose stiffness varies ±20 %
    (the force profile f_c varies, the motion does not)."""
    T = CONTACT.duration_s
    t = np.arange(0.0, 1.5 * T + 1e-9, DT)
    s = np.clip(t / (0.9 * T), 0.0, 1.0)
    surface, k = 0.02, rng.uniform(800.0, 1200.0)  # [m] below the start, [N/m]
    depth = 0.03 * min_jerk_basis(s)  # [m] downwards
    y = HOME + np.array([0.0, 0.0, -1.0]) * depth[:, None]
    fz = k * np.maximum(depth - surface, 0.0)
    f = np.stack([0.05 * fz, np.zeros_like(fz), fz], -1)
    return Demonstration(DT, y, {"f_c": f})


def rmse_pct(y: FloatArray, demo: Demonstration) -> float:
    return float(100 * np.sqrt(np.mean(np.sum((y - demo.y) ** 2, axis=1))) / demo.amplitude_m)


@pytest.fixture(scope="module")
def reach() -> tuple[DMP, list[Demonstration]]:
    rng = np.random.default_rng(4)
    demos = [reach_demo(rng) for _ in range(10)]
    return DMP.fit(REACH, demos, ridge=1e-5, n_basis=15, max_dt_s=0.005), demos


@pytest.mark.parametrize("skill", list(SKILLS))
def test_parameter_count_in_the_hundreds(skill: str) -> None:
    dmp = DMP(SKILLS[skill])
    assert 50 <= dmp.n_params <= 400
    theta = np.random.default_rng(0).normal(size=dmp.n_params)
    dmp.set_params(theta)
    np.testing.assert_array_equal(dmp.get_params(), theta)


def test_reach_reproduces_each_demonstration(reach: tuple[DMP, list[Demonstration]]) -> None:
    dmp, demos = reach
    np.testing.assert_allclose(dmp.goals["b_f"], np.mean([d.features["b_f"][-1] for d in demos], axis=0))
    # The target prior is the mean sensed object position.
    np.testing.assert_allclose(dmp.targets["d_f"], np.mean([d.y[0] + d.features["d_f"][0] for d in demos], axis=0))
    errs = []
    for d in demos:
        _, y, _ = dmp.integrate(dmp.demo_phi(d), d.t[-1], DT, y0=d.y[0])
        errs.append(rmse_pct(y, d))
    assert max(errs) < 1.0, errs


def test_press_reproduces_each_demonstration() -> None:
    rng = np.random.default_rng(5)
    demos = [press_demo(rng) for _ in range(10)]
    dmp = DMP.fit(CONTACT, demos, n_basis=15, max_dt_s=0.005)
    errs = []
    for d in demos:
        _, y, _ = dmp.integrate(dmp.demo_phi(d), d.t[-1], DT, y0=d.y[0])
        errs.append(rmse_pct(y, d))
    assert max(errs) < 1.0, errs


def test_reaches_its_goal(reach: tuple[DMP, list[Demonstration]]) -> None:
    """Features held at their final values: the DMP settles at the demonstration's end point,
    which is the rest point y_0 + Σ φ_i W[i, :, K] of eq. 1–2."""
    dmp, demos = reach
    for d in demos[:3]:
        phi = dmp.demo_phi(d)
        _, y, acc = dmp.integrate(phi, 12 * REACH.duration_s, 0.02, y0=d.y[0])
        assert np.linalg.norm(y[-1] - d.y[-1]) < 0.01 * d.amplitude_m
        np.testing.assert_allclose(y[-1], dmp.goal(phi[-1], d.y[0]), atol=1e-3 * d.amplitude_m)
        assert np.linalg.norm(acc[-1]) < 1e-3


def test_zero_weights_rest_at_the_attractor_moved_to_the_sensed_target() -> None:
    """Zero parameters: the fixed attractor gain alone moves the rest point from y_0 to the
    sensed target y + d (κ = 1); with a zero target the DMP rests at y_0."""
    dmp = DMP(REACH)
    y0 = np.array([0.3, -0.1, 0.4])
    phi = np.ones(REACH.n_phi)
    _, y, _ = dmp.integrate(phi, 3 * REACH.duration_s, 0.01, y0=y0, yd0=[0.2, 0.0, -0.1])
    np.testing.assert_allclose(y[-1], y0 + ATTRACTOR_GAIN * REACH.features[0].scale * phi[:3], atol=1e-4)
    phi[REACH.slices()["d_f"]] = 0.0
    _, y, _ = dmp.integrate(phi, 3 * REACH.duration_s, 0.01, y0=y0, yd0=[0.2, 0.0, -0.1])
    np.testing.assert_allclose(y[-1], y0, atol=1e-4)


def rocker_press_demo(rng: np.random.Generator, height_m: float) -> Demonstration:
    """The breaker's press: from ``height_m`` above the sensed rocker g (where a fast hand-over
    leaves the finger) to the latch depth 1.6 cm below it, then at rest; d^n = g − y, the
    contact point p_c at its goal throughout."""
    T = TURN_BREAKER.duration_s
    t = np.arange(0.0, 1.5 * T + 1e-9, DT)
    s = np.clip(t / (rng.uniform(0.85, 0.95) * T), 0.0, 1.0)
    g = OBJ + rng.uniform(-0.01, 0.01, 3)
    y = g + np.array([0.0, 0.0, height_m]) + np.array([0.0, 0.0, -0.016 - height_m]) * min_jerk_basis(s)[:, None]
    return Demonstration(DT, y, {"d_n": g - y, "p_c": np.zeros((t.size, 2))})


def test_breaker_press_ends_at_its_depth_below_the_rocker_from_any_start_height() -> None:
    """The rocker latches only in a narrow band of press depths, while the hand-over leaves the
    finger 1.2–2.1 cm above it. With d^n as a target feature the press ends 1.6 cm below the
    sensed rocker from every start height; with the paper's [1, p_g − p_c] alone it is a
    displacement from its start, and its end inherits the spread of the start heights."""
    rng = np.random.default_rng(7)
    demos = [rocker_press_demo(rng, h) for h in np.linspace(0.012, 0.021, 10)]
    paper = Skill("turn_breaker", TURN_BREAKER.duration_s, TURN_BREAKER.features[1:])
    assert [f.name for f in paper.features] == ["one", "p_c_err"]
    depth = {}
    for skill in (TURN_BREAKER, paper):
        dmp = DMP.fit(skill, demos, n_basis=10, max_dt_s=0.005)
        ends = []
        for h in (0.012, 0.0165, 0.021):
            start = OBJ + np.array([0.0, 0.0, h])
            # d^n = g − y as the finger moves: the target feature y + d − y_0 stays g − y_0.
            phi = dmp.phi({"d_n": OBJ - start, "p_c": np.zeros(2)}, y=start, y0=start)
            _, y, _ = dmp.integrate(phi, 3 * skill.duration_s, DT, y0=start)
            ends.append(y[-1, 2] - OBJ[2])
        depth[skill is TURN_BREAKER] = np.array(ends)
    np.testing.assert_allclose(depth[True], -0.016, atol=1e-3)
    assert np.ptp(depth[False]) > 0.005, depth[False]


def test_closed_loop_reach_from_new_starts_is_stable_and_arrives(reach: tuple[DMP, list[Demonstration]]) -> None:
    """Features fed back from the motion (d^f = g − y, b^f from d^f), starts inside and 5 cm
    outside the demonstrated ±10 cm, objects moved: the fitted reach converges above the
    object (within 1 cm) with no overshoot past 10 % of the move."""
    dmp, _ = reach
    rng = np.random.default_rng(9)
    for k in range(6):
        obj = OBJ + rng.uniform(-0.03, 0.03, 3) * np.array([1.0, 1.0, 0.0])
        y0 = HOME + rng.uniform(-0.15 if k % 2 else -0.1, 0.15 if k % 2 else 0.1, 3)

        def fb(_t: float, st: DMPState, obj: FloatArray = obj) -> FloatArray:
            d = obj - st.y
            return dmp.phi({"d_f": d, "b_f": bbox(d)})

        _, y, acc = dmp.integrate(fb, 2.5 * REACH.duration_s, 0.01, y0=y0)
        target = obj + PREGRASP
        assert np.all(np.isfinite(acc))
        assert np.linalg.norm(y[-1] - target) < 0.01, (k, y[-1] - target)
        move = np.linalg.norm(target - y0)
        along = (y - y0) @ (target - y0) / move
        assert along.max() < 1.1 * move


def test_bounded_for_random_weights_with_feature_feedback() -> None:
    """Random weights, features fed back from y (d^f = g − y, b^f from d^f): no blow-up over 3T;
    |y − y_0| stays within the bound set by clipped features and bounded bases."""
    rng = np.random.default_rng(6)
    for _ in range(3):
        dmp = DMP(REACH, max_dt_s=0.005)
        dmp.set_params(rng.normal(0.0, 1.0, dmp.n_params))

        def fb(_t: float, st: DMPState, dmp: DMP = dmp) -> FloatArray:
            d = OBJ - st.y
            return dmp.phi({"d_f": d, "b_f": bbox(d)})

        _, y, acc = dmp.integrate(fb, 3 * REACH.duration_s, 0.01, y0=HOME)
        W = np.abs(dmp.effective_weights)
        bound = dmp.phi_clip * (W[:, :, :-1].max(axis=2) + W[:, :, -1]).sum(axis=0)  # (3,) [m]
        assert np.all(np.isfinite(y)) and np.all(np.isfinite(acc))
        assert np.all(np.abs(y - HOME) <= bound * (1 + 1e-6) + 1e-9)


def test_zero_feature_gives_zero_forcing_from_that_term() -> None:
    rng = np.random.default_rng(7)
    dmp = DMP(REACH)
    dmp.set_params(rng.normal(size=dmp.n_params))
    phi = rng.normal(size=REACH.n_phi)
    sl = REACH.slices()
    phi[sl["b_f_err"]] = 0.0
    for x in (1.0, 0.8, 0.3, 1e-3):
        terms = dmp.forcing_terms(x, phi)
        np.testing.assert_array_equal(terms["b_f_err"], np.zeros(3))
        assert np.linalg.norm(terms["d_f"]) > 0
        np.testing.assert_allclose(sum(terms.values()), dmp.forcing(x, phi), rtol=1e-12, atol=1e-12)


def test_invalid_or_masked_state_entry_gives_zero_feature() -> None:
    dmp = DMP(REACH, goals={"b_f": [300.0, 200.0, 50.0, 60.0]})
    entries = {n: Entry(np.ones(SIZES[n]), 0.0, True) for n in SIZES}
    entries["b_f"] = Entry(np.array([310.0, 190.0, 40.0, 50.0]), 0.5, False)
    phi = dmp.phi_from_state(BlendingState(0.0, entries))
    sl = REACH.slices()
    np.testing.assert_array_equal(phi[sl["b_f_err"]], 0.0)
    np.testing.assert_allclose(phi[sl["d_f"]], 1.0 / 0.1)
    assert phi[sl["one"]][0] == 1.0


def test_basis_and_phase() -> None:
    dmp = DMP(REACH)
    T = REACH.duration_s
    assert dmp.tau == pytest.approx(0.5 / T)
    assert dmp.phase(T) == pytest.approx(np.exp(-0.5))
    b = dmp.basis(np.array([1.0, float(dmp.phase(T)), 0.1])) / (dmp.alpha_z * dmp.beta_z)
    np.testing.assert_allclose(b[:, -1], [0.0, 1.0, 1.0], atol=1e-12)  # ψ_0: min-jerk 0 → 1 over T
    np.testing.assert_allclose(b[:, :-1].sum(axis=1), [1.0, np.exp(-0.5), 0.1])  # x Σψw/Σψ, w = 1


def test_briefly_invalid_entries_are_held_with_their_age() -> None:
    """An invalid entry keeps its last valid value up to its hold limit (then neutral); a
    target is held as the sensed position in the base frame, so d follows the arm's motion;
    before it is ever seen the demonstrations' prior target stands in."""
    prior = np.array([0.6, 0.0, 0.1])
    hold = FeatureHold(REACH, {"d_f": prior})
    b, y = np.array([300.0, 200.0, 50.0, 60.0]), np.array([0.4, 0.0, 0.5])
    raw, ok = hold.update(0.0, {"d_f": np.zeros(3), "b_f": b}, {"d_f": False, "b_f": True}, y)
    np.testing.assert_allclose(raw["d_f"], prior - y)
    assert ok["d_f"] and hold.age_s["d_f"] == np.inf
    g = np.array([0.61, 0.01, 0.1])
    hold.update(0.1, {"d_f": g - y, "b_f": b}, {"d_f": True, "b_f": True}, y, {"d_f": 0.02})
    y2 = np.array([0.5, 0.0, 0.3])
    raw, ok = hold.update(0.4, {"d_f": np.zeros(3), "b_f": b * 0}, {"d_f": False, "b_f": False}, y2)
    np.testing.assert_allclose(raw["d_f"], g - y2)
    np.testing.assert_allclose(raw["b_f"], b)
    assert ok["b_f"] and hold.age_s["b_f"] == pytest.approx(0.3) and hold.age_s["d_f"] == pytest.approx(0.32)
    raw, ok = hold.update(
        0.1 + REACH.features[2].hold_s + 0.01, {"d_f": np.zeros(3), "b_f": b}, {"d_f": False, "b_f": False}, y2
    )
    assert not ok["b_f"] and ok["d_f"]
    dmp = DMP(REACH, goals={"b_f": b})
    np.testing.assert_array_equal(dmp.phi(raw, ok, y2, y)[REACH.slices()["b_f_err"]], 0.0)


def test_feature_ridge_silences_one_feature_and_names_a_wrong_one(reach: tuple[DMP, list[Demonstration]]) -> None:
    """A large ridge multiplier on the box feedback drives its weights to ~0 while the target
    feature still carries the reach to its goal; an unknown feature name is refused by name."""
    _, demos = reach
    plain = DMP.fit(REACH, demos, ridge=1e-5, n_basis=15, max_dt_s=0.005)
    quiet = DMP.fit(REACH, demos, ridge=1e-5, n_basis=15, max_dt_s=0.005, feature_ridge={"b_f_err": 1e8})
    box = REACH.slices()["b_f_err"]
    assert np.abs(quiet.weights[box]).max() < 1e-3 * np.abs(plain.weights[box]).max()
    d = demos[0]
    _, y, _ = quiet.integrate(quiet.demo_phi(d), d.t[-1], d.dt_s, y0=d.y[0])
    assert np.linalg.norm(y[-1] - d.y[-1]) < 0.01  # still arrives (within 1 cm) on the target feature
    with pytest.raises(ConfigError, match=r"feature_ridge\.b_n_err"):
        DMP.fit(REACH, demos, feature_ridge={"b_n_err": 10.0})
