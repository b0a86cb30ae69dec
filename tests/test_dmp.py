"""Sensor-fed DMP (pbhw.dmp): regression reproduces demonstrations, goal, boundedness, features."""

from __future__ import annotations

import numpy as np
import pytest

from pbhw.blending_state import SIZES, BlendingState, Entry
from pbhw.dmp import CONTACT, DMP, REACH, SKILLS, Demonstration, DMPState, min_jerk
from pbhw.samples import FloatArray

DT = 0.01
HOME = np.array([0.4, 0.0, 0.5])
OBJ = np.array([0.6, 0.1, 0.1])
PREGRASP = np.array([0.0, 0.0, 0.1])  # the reach stops 10 cm above the object


def bbox(d: FloatArray, size: float = 1.0) -> FloatArray:
    """A wrist camera looking down: object box (cx, cy, w, h) [px] from d = g_obj − p_ee [m]."""
    z = np.maximum(-d[..., 2], 0.05)
    f = 400.0
    return np.stack([320 + f * d[..., 0] / z, 240 + f * d[..., 1] / z, f * 0.06 * size / z, f * 0.08 * size / z], -1)


def reach_demo(rng: np.random.Generator) -> Demonstration:
    """Human-like reach from home to above the object: duration ±5 %, curved path (±2 cm
    bow), object size ±10 %; then rests. Features d^f and b^f vary along it."""
    T = REACH.duration_s
    Td = T * rng.uniform(0.85, 0.95)
    t = np.arange(0.0, 1.4 * T + 1e-9, DT)
    s = np.clip(t / Td, 0.0, 1.0)
    y = HOME + (OBJ + PREGRASP - HOME) * min_jerk(s)[:, None]
    y += rng.uniform(-0.02, 0.02, 3) * (np.sin(np.pi * s) ** 2)[:, None]
    d = OBJ - y
    return Demonstration(DT, y, {"d_f": d, "b_f": bbox(d, rng.uniform(0.9, 1.1))})


def press_demo(rng: np.random.Generator) -> Demonstration:
    """Press 3 cm down, in contact after 2 cm, onto a surface whose stiffness varies ±20 %
    (the force profile f_c varies, the motion does not)."""
    T = CONTACT.duration_s
    t = np.arange(0.0, 1.5 * T + 1e-9, DT)
    s = np.clip(t / (0.9 * T), 0.0, 1.0)
    surface, k = 0.02, rng.uniform(800.0, 1200.0)  # [m] below the start, [N/m]
    depth = 0.03 * min_jerk(s)  # [m] downwards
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
    return DMP.fit(REACH, demos, n_basis=15, max_dt_s=0.005), demos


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
    errs = []
    for d in demos:
        _, y, _ = dmp.integrate(dmp.phi(d.features), d.t[-1], DT, y0=d.y[0])
        errs.append(rmse_pct(y, d))
    assert max(errs) < 1.0, errs


def test_press_reproduces_each_demonstration() -> None:
    rng = np.random.default_rng(5)
    demos = [press_demo(rng) for _ in range(10)]
    dmp = DMP.fit(CONTACT, demos, n_basis=15, max_dt_s=0.005)
    errs = []
    for d in demos:
        _, y, _ = dmp.integrate(dmp.phi(d.features), d.t[-1], DT, y0=d.y[0])
        errs.append(rmse_pct(y, d))
    assert max(errs) < 1.0, errs


def test_reaches_its_goal(reach: tuple[DMP, list[Demonstration]]) -> None:
    """Features held at their final values: the DMP settles at the demonstration's end point,
    which is the rest point y_0 + Σ φ_i W[i, :, K] of eq. 1–2."""
    dmp, demos = reach
    for d in demos[:3]:
        phi = dmp.phi(d.features)
        _, y, acc = dmp.integrate(phi, 12 * REACH.duration_s, 0.02, y0=d.y[0])
        assert np.linalg.norm(y[-1] - d.y[-1]) < 0.01 * d.amplitude_m
        np.testing.assert_allclose(y[-1], dmp.goal(phi[-1], d.y[0]), atol=1e-3 * d.amplitude_m)
        assert np.linalg.norm(acc[-1]) < 1e-3


def test_zero_weights_rest_at_the_attractor() -> None:
    dmp = DMP(REACH)
    y0 = np.array([0.3, -0.1, 0.4])
    _, y, _ = dmp.integrate(np.ones(REACH.n_phi), 3 * REACH.duration_s, 0.01, y0=y0, yd0=[0.2, 0.0, -0.1])
    np.testing.assert_allclose(y[-1], y0, atol=1e-4)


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
        W = np.abs(dmp.weights)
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
