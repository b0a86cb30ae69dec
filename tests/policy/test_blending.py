"""Blending strategies (eq. 3–5), the eq. 6–7 primitive updates, and checkpoints."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from pbhw.errors import ConfigError
from pbhw.policy.blending import (
    BlendablePrimitive,
    BlendedPolicy,
    BlendingStrategy,
    DMPPrimitive,
    action_to_ratios,
    softmax,
    update_primitives,
)
from pbhw.policy.blending_checkpoint import BlendingCheckpointError
from pbhw.policy.state_blending import StateBlendingStrategy
from pbhw.policy.time_blending import TimeBlendingStrategy
from pbhw.samples import FloatArray
from pbhw.sensing.blending_state import AblationMask, BlendingState, BlendObservation, Entry, TargetHold

torch.set_num_threads(1)


@dataclass
class SpringPrimitive:
    """Stand-in for a DMP: a critically damped spring to a target that moves from y_0 (phase
    x = 1) to the goal g (x → 0), target = g + x (y_0 − g). Satisfies :class:`BlendablePrimitive`
    (x, y0, tau, acceleration).

    ``own_clock_dt_s`` set: the primitive advances its own phase by ẋ = −τx on every call and
    nobody touches y_0 — the naive alternative to eq. 6–7 (all primitives on the episode clock).
    """

    goal_m: FloatArray
    tau: float = 2.0
    k: float = 25.0
    x: float = 1.0
    y0: FloatArray = field(default_factory=lambda: np.zeros(3))
    own_clock_dt_s: float | None = None

    def acceleration(self, y: FloatArray, yd: FloatArray, state: Any) -> FloatArray:
        target = self.goal_m + self.x * (self.y0 - self.goal_m)
        out: FloatArray = self.k * (target - y) - 2.0 * np.sqrt(self.k) * yd
        if self.own_clock_dt_s is not None:
            self.x *= float(np.exp(-self.tau * self.own_clock_dt_s))
        return out


class SwitchStrategy(BlendingStrategy):
    """All weight on primitive 0 before ``t_switch_s``, on primitive 1 from then on."""

    def __init__(self, t_switch_s: float) -> None:
        self.t_switch_s = t_switch_s

    @property
    def n_primitives(self) -> int:
        return 2

    def ratios(self, t_s: float, state: BlendingState | FloatArray | None = None) -> FloatArray:
        return np.array([1.0, 0.0]) if t_s < self.t_switch_s else np.array([0.0, 1.0])


def _rollout(policy: BlendedPolicy, t_end_s: float, dt_s: float = 0.01) -> dict[str, np.ndarray]:
    """Point mass ÿ = a_t from rest at the origin, semi-implicit Euler."""
    y, yd = np.zeros(3), np.zeros(3)
    policy.reset(y)
    ts, ys, accs, y0s, xs = [], [], [], [], []
    for i in range(round(t_end_s / dt_s)):
        t = i * dt_s
        ts.append(t)
        ys.append(y.copy())
        y0s.append(np.stack([p.y0.copy() for p in policy.primitives]))
        xs.append([p.x for p in policy.primitives])
        step = policy.step(t, y, yd, None, dt_s)
        accs.append(step.acceleration)
        yd = yd + dt_s * step.acceleration
        y = y + dt_s * yd
    return {"t": np.array(ts), "y": np.array(ys), "acc": np.array(accs), "y0": np.array(y0s), "x": np.array(xs)}


# ------------------------------------------------------------------ eq. 3, 6, 7


def test_stand_in_satisfies_protocol() -> None:
    assert isinstance(SpringPrimitive(np.zeros(3)), BlendablePrimitive)


def test_blended_output_is_convex_combination() -> None:
    prims = [SpringPrimitive(np.array([0.1, 0, 0])), SpringPrimitive(np.array([0, 0.2, 0]))]
    strategy = TimeBlendingStrategy(2, 3, 1.0, theta=np.array([1.0, -1.0, 0.0, 0.5, 2.0, 0.0]))
    policy = BlendedPolicy(prims, strategy)
    policy.reset(np.zeros(3))
    for p in prims:
        p.x = 0.5
    y, yd = np.array([0.01, 0.02, 0.0]), np.array([0.1, 0.0, -0.1])
    step = policy.step(0.3, y, yd, None, 0.01)
    beta = strategy.ratios(0.3)
    np.testing.assert_allclose(step.ratios, beta)
    want = beta[0] * step.primitive_accelerations[0] + beta[1] * step.primitive_accelerations[1]
    np.testing.assert_allclose(step.acceleration, want, atol=1e-12)


def test_update_rule_eq6_eq7() -> None:
    prims = [SpringPrimitive(np.zeros(3), tau=2.0), SpringPrimitive(np.zeros(3), tau=1.0)]
    prims[0].y0, prims[1].y0 = np.array([1.0, 0, 0]), np.array([0.0, 1.0, 0])
    prims[0].x, prims[1].x = 0.8, 0.6
    y = np.array([0.0, 0.0, 1.0])
    update_primitives(prims, np.array([0.75, 0.25]), y, 0.1)
    assert prims[0].x == pytest.approx(0.8 * np.exp(-0.75 * 2.0 * 0.1))
    assert prims[1].x == pytest.approx(0.6 * np.exp(-0.25 * 1.0 * 0.1))
    np.testing.assert_allclose(prims[0].y0, [0.75, 0.0, 0.25])
    np.testing.assert_allclose(prims[1].y0, [0.0, 0.25, 0.75])
    with pytest.raises(ValueError, match="shape"):
        update_primitives(prims, np.array([1.0, 0.0, 0.0]), y, 0.1)


def test_new_primitive_starts_from_current_position() -> None:
    """Hard switch 0 → 1 at 3 s. With eq. 6–7 primitive 1 has not started (x = 1) and its y_0 is
    where the arm is, so the blended acceleration stays continuous and primitive 1's movement
    starts from there. Without them (every primitive on the episode clock from t = 0, y_0 the
    episode start) primitive 1 is already at the end of its movement and the output jumps."""
    dt, t_sw = 0.01, 3.0
    i_sw = round(t_sw / dt)
    g0, g1 = np.array([0.3, 0.0, 0.1]), np.array([0.3, 0.2, -0.1])

    def run(update: bool) -> dict[str, np.ndarray]:
        clock = None if update else dt
        prims = [SpringPrimitive(g0, own_clock_dt_s=clock), SpringPrimitive(g1, own_clock_dt_s=clock)]
        return _rollout(BlendedPolicy(prims, SwitchStrategy(t_sw), update_primitives=update), 7.0, dt)

    on, off = run(True), run(False)
    # Primitive 1 waited: phase 1 until it took over, then its own canonical system.
    assert np.all(on["x"][: i_sw + 1, 1] == 1.0)
    assert on["x"][-1, 1] < 1e-3
    assert off["x"][i_sw, 1] < 1e-2
    # Its initial position is the current position at the switch.
    np.testing.assert_allclose(on["y0"][i_sw, 1], on["y"][i_sw - 1], atol=1e-12)
    assert np.linalg.norm(on["y0"][i_sw, 1] - on["y"][i_sw]) < 1e-3
    assert np.linalg.norm(off["y0"][i_sw, 1]) == 0.0
    # Continuity of the blended output across the switch (vs. the uncorrected jump).
    jump_on = np.linalg.norm(on["acc"][i_sw] - on["acc"][i_sw - 1])
    jump_off = np.linalg.norm(off["acc"][i_sw] - off["acc"][i_sw - 1])
    assert jump_on < 0.05, jump_on
    assert jump_off > 5.0, jump_off
    # Both reach primitive 1's goal.
    np.testing.assert_allclose(on["y"][-1], g1, atol=5e-3)


def test_smooth_time_blend_hand_over() -> None:
    """The same hand-over through the time-dependent strategy: smooth, no overshoot, ends at g1."""
    g0, g1 = np.array([0.3, 0.0, 0.0]), np.array([0.3, 0.2, 0.0])
    theta = np.array([[8.0, -8.0], [8.0, -8.0], [-8.0, 8.0], [-8.0, 8.0]])  # 0 first, then 1
    strategy = TimeBlendingStrategy(2, 4, 6.0, theta=theta)
    prims = [SpringPrimitive(g0), SpringPrimitive(g1)]
    out = _rollout(BlendedPolicy(prims, strategy), 9.0)
    np.testing.assert_allclose(out["y"][-1], g1, atol=1e-2)
    assert np.max(np.linalg.norm(np.diff(out["acc"], axis=0), axis=1)) < 0.2
    assert np.all(out["y"] > -1e-3) and np.all(out["y"] < np.array([0.3, 0.2, 0.0]) + 5e-3)


# ------------------------------------------------------------------ time-dependent (eq. 4)


def test_time_strategy_sums_to_one_and_shapes() -> None:
    rng = np.random.default_rng(0)
    strategy = TimeBlendingStrategy(3, 5, 4.0, theta=rng.normal(0.0, 3.0, 15))
    assert strategy.n_params == 15
    t = np.linspace(-1.0, 6.0, 200)
    r = strategy.ratios_over(t)
    assert r.shape == (200, 3)
    np.testing.assert_allclose(r.sum(axis=1), 1.0, atol=1e-12)
    assert np.all(r >= 0.0)
    np.testing.assert_allclose(strategy.bases(t).sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(strategy.ratios(1.3), strategy.ratios_over(np.array([1.3]))[0])
    np.testing.assert_allclose(TimeBlendingStrategy(3, 5, 4.0).ratios(2.0), np.full(3, 1 / 3))
    # Huge θ: no overflow.
    big = TimeBlendingStrategy(3, 5, 4.0, theta=np.full(15, 1e6) * np.tile([1, 0, -1], 5))
    assert np.all(np.isfinite(big.ratios_over(t)))


def test_time_strategy_follows_theta() -> None:
    """θ favouring primitive m on basis l (a time window) gives it > 0.9 of the blend there."""
    L, M = 6, 3
    strategy = TimeBlendingStrategy(M, L, 5.0)
    theta = np.zeros((L, M))
    windows = {0: (0, 1), 1: (2, 3), 2: (4, 5)}  # primitive → bases it holds
    for m, ls in windows.items():
        for l_ in ls:
            theta[l_, m] = 6.0
    strategy.theta = theta.ravel()
    np.testing.assert_array_equal(strategy.theta.reshape(L, M), theta)
    for m, ls in windows.items():
        for l_ in ls:
            t = strategy.centres_s[l_]
            r = strategy.ratios(t)
            assert r[m] > 0.9, (m, t, r)
    # Flat vector layout: θ_{l,m} = theta[l·M + m].
    strategy.theta = np.eye(1, L * M, 4 * M + 2).ravel() * 10.0
    assert np.argmax(strategy.ratios(strategy.centres_s[4])) == 2
    with pytest.raises(ValueError, match="L·M"):
        strategy.theta = np.zeros(5)


# ------------------------------------------------------------------ state-dependent (eq. 5)


def test_state_strategy_is_softmax_of_actor_mode() -> None:
    strategy = StateBlendingStrategy.create(seed=3)
    d = BlendingState.size()
    assert strategy.state_dim == d and strategy.n_primitives == 3
    hidden = [m for m in strategy.actor.trunk if isinstance(m, torch.nn.Linear)]
    assert [h.out_features for h in hidden] == [256, 256]
    s = np.random.default_rng(1).normal(size=d)
    r = strategy.ratios(0.0, s)
    assert r.shape == (3,) and abs(r.sum() - 1.0) < 1e-12 and np.all(r >= 0)
    with torch.no_grad():
        a = strategy.actor.deterministic(torch.as_tensor(s, dtype=torch.float32)[None])[0].double().numpy()
    np.testing.assert_allclose(r, action_to_ratios(a), atol=1e-6)
    with pytest.raises(ValueError, match="shape"):
        strategy.ratios(0.0, np.zeros(d + 1))


def test_state_strategy_reads_blending_state_under_mask() -> None:
    mask = AblationMask.parse("-p_c")
    strategy = StateBlendingStrategy.create(mask=mask, seed=0)
    entries = {
        n: Entry(np.full(k, 1.0 + i), 0.0, True)
        for i, (n, k) in enumerate({"b_f": 4, "b_n": 4, "f_c": 3, "p_c": 2, "d_f": 3, "d_n": 3}.items())
    }
    state = BlendingState(0.0, entries)
    np.testing.assert_allclose(strategy.ratios(0.0, state), strategy.ratios(0.0, state.vector(mask)))


def test_target_hold_keeps_a_lost_target_where_it_was_seen_as_the_arm_moves() -> None:
    """A static target g seen from p1 and then lost: from p2 the held d is g − p2 (valid, aged
    since the sighting); the box lost with it stays lost, a seen target passes as it is, and
    reset() forgets the sighting. The state strategy with hold_targets reads the held state."""
    g = np.array([0.6, 0.1, 0.05])
    p1, p2 = np.array([0.4, 0.0, 0.3]), np.array([0.5, 0.05, 0.2])

    def state(t: float, p: FloatArray, seen: bool) -> BlendingState:
        entries = dict(BlendingState(t).entries)
        entries["d_n"] = Entry(np.array([0.0, 0.0, -0.1]), 0.02, True)
        if seen:
            entries["d_f"] = Entry(g - p, 0.03, True)
            entries["b_f"] = Entry(np.array([320.0, 240.0, 50.0, 40.0]), 0.03, True)
        return BlendingState(t, entries, p_ee_m=p)

    hold = TargetHold()
    first = hold(state(1.0, p1, True))
    np.testing.assert_array_equal(first["d_f"].value, g - p1)
    later = hold(state(1.5, p2, False))
    assert later["d_f"].valid and later["d_f"].age_s == pytest.approx(0.53)
    np.testing.assert_allclose(later["d_f"].value, g - p2, atol=1e-12)
    assert not later["b_f"].valid
    np.testing.assert_array_equal(later["d_n"].value, [0.0, 0.0, -0.1])
    hold.reset()
    assert not hold(state(2.0, p2, False))["d_f"].valid
    strategy = StateBlendingStrategy.create(seed=0, hold_targets=True)
    plain = StateBlendingStrategy(strategy.actor)
    strategy.ratios(1.0, state(1.0, p1, True))
    lost = state(1.5, p2, False)
    held = TargetHold()
    held(state(1.0, p1, True))
    np.testing.assert_array_equal(strategy.ratios(1.5, lost), plain.ratios(1.5, held(lost)))
    assert not np.array_equal(strategy.ratios(1.5, lost), plain.ratios(1.5, lost))
    strategy.reset()
    np.testing.assert_array_equal(strategy.ratios(1.5, lost), plain.ratios(1.5, lost))


class RecordingStrategy(SwitchStrategy):
    """The switch strategy, keeping every state it was asked with (phases wanted)."""

    uses_phases = True

    def __init__(self, t_switch_s: float) -> None:
        super().__init__(t_switch_s)
        self.seen: list[Any] = []

    def ratios(self, t_s: float, state: BlendingState | FloatArray | None = None) -> FloatArray:
        self.seen.append(state)
        return super().ratios(t_s, state)


def test_blended_policy_shows_its_strategy_each_primitives_phase_and_the_observation_takes_it() -> None:
    """The strategy is asked with s_t carrying the primitives' canonical states as they are
    before the step's eq. 6 update (1 at the start; only the blended-in primitive's decays);
    BlendObservation appends them to the masked vector, and refuses a state without them."""
    prims = [SpringPrimitive(np.array([0.1, 0.0, 0.0])), SpringPrimitive(np.array([0.0, 0.1, 0.0]))]
    strategy = RecordingStrategy(t_switch_s=0.05)
    policy = BlendedPolicy(prims, strategy)
    policy.reset(np.zeros(3))
    y, yd, dt = np.zeros(3), np.zeros(3), 0.01
    expected = []
    for k in range(10):
        expected.append([p.x for p in prims])
        policy.step(k * dt, y, yd, BlendingState(k * dt), dt)
    phases = np.array([s.phases for s in strategy.seen])
    np.testing.assert_array_equal(phases, expected)
    np.testing.assert_array_equal(phases[0], [1.0, 1.0])
    assert phases[5, 0] < 1.0 and phases[5, 1] == 1.0 and phases[9, 1] < 1.0  # reach, then primitive 1
    np.testing.assert_allclose(phases[5, 0], np.exp(-prims[0].tau * 5 * dt))
    mask = AblationMask.parse("-p_c")
    observe = BlendObservation(mask, n_phases=2)
    state = strategy.seen[7]
    obs = observe(state)
    assert obs.shape == (observe.size(),) == (BlendingState.size() + 2,)
    np.testing.assert_array_equal(obs, np.concatenate([state.vector(mask), state.phases]))
    np.testing.assert_array_equal(BlendObservation(mask)(state), state.vector(mask))
    with pytest.raises(ValueError, match="2 primitive phases"):
        observe(BlendingState(0.0))
    plain = SwitchStrategy(t_switch_s=0.05)  # a strategy that does not read them is not given them
    quiet = BlendedPolicy(prims, plain)
    seen: list[Any] = []
    plain.ratios = lambda t_s, state=None: seen.append(state) or SwitchStrategy.ratios(plain, t_s, state)  # type: ignore[method-assign]
    quiet.reset(np.zeros(3))
    quiet.step(0.0, y, yd, BlendingState(0.0), dt)
    assert seen[0].phases is None
    with_phases = StateBlendingStrategy.create(n_primitives=2, seed=1, phases=True)
    assert with_phases.state_dim == BlendingState.size() + 2
    np.testing.assert_array_equal(with_phases.ratios(0.0, state), with_phases.ratios(0.0, obs))


def test_softmax_helpers() -> None:
    r = softmax(np.array([1000.0, 0.0, -1000.0]))
    np.testing.assert_allclose(r, [1.0, 0.0, 0.0])
    assert action_to_ratios(np.array([1.0, -1.0, -1.0]))[0] > 0.999


# ------------------------------------------------------------------ checkpoints


def test_state_checkpoint_round_trip(tmp_path: Path) -> None:
    mask = AblationMask.parse("b^f,f_c,p_c")
    strategy = StateBlendingStrategy.create(mask=mask, seed=7)
    strategy.actor.set_normalization(np.full(strategy.state_dim, 2.0), np.full(strategy.state_dim, 3.0))
    path = tmp_path / "blend_state.pt"
    strategy.save(path)
    loaded = StateBlendingStrategy.load(path, state_dim=strategy.state_dim, n_primitives=3, mask=mask)
    assert str(loaded.mask) == str(mask) and loaded.hold is None
    StateBlendingStrategy.create(mask=mask, seed=7, hold_targets=True).save(tmp_path / "held.pt")
    assert StateBlendingStrategy.load(tmp_path / "held.pt").hold is not None
    assert not loaded.phases
    StateBlendingStrategy.create(seed=7, phases=True).save(tmp_path / "phases.pt")
    assert StateBlendingStrategy.load(tmp_path / "phases.pt").phases
    states = np.random.default_rng(0).normal(0.0, 5.0, (20, strategy.state_dim))
    for s in states:
        np.testing.assert_array_equal(loaded.ratios(0.0, s), strategy.ratios(0.0, s))
    # Into an existing strategy of the same shape.
    other = StateBlendingStrategy.create(mask=mask, seed=8)
    assert not np.array_equal(other.ratios(0.0, states[0]), strategy.ratios(0.0, states[0]))
    other.load_state_dict(torch.load(path, weights_only=True))
    np.testing.assert_array_equal(other.ratios(0.0, states[0]), strategy.ratios(0.0, states[0]))


def test_state_checkpoint_mismatch_raises(tmp_path: Path) -> None:
    path = tmp_path / "blend_state.pt"
    StateBlendingStrategy.create(state_dim=10, n_primitives=3).save(path)
    with pytest.raises(BlendingCheckpointError, match=r"state_dim=10.*state_dim=25"):
        StateBlendingStrategy.load(path, state_dim=25)
    with pytest.raises(BlendingCheckpointError, match=r"n_primitives=3.*n_primitives=4"):
        StateBlendingStrategy.load(path, n_primitives=4)
    with pytest.raises(BlendingCheckpointError, match="ablation mask"):
        StateBlendingStrategy.load(path, mask=AblationMask.parse("-f_c"))
    wrong = StateBlendingStrategy.create(state_dim=10, n_primitives=4)
    with pytest.raises(BlendingCheckpointError, match=r"n_primitives=3, this strategy has n_primitives=4"):
        wrong.load_state_dict(torch.load(path, weights_only=True), source=str(path))
    # A time checkpoint is not a state checkpoint, and garbage is not a checkpoint.
    TimeBlendingStrategy(3, 4, 2.0).save(tmp_path / "time.pt")
    with pytest.raises(BlendingCheckpointError, match="format"):
        StateBlendingStrategy.load(tmp_path / "time.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(BlendingCheckpointError, match="not a readable"):
        StateBlendingStrategy.load(tmp_path / "junk.pt")


def test_time_checkpoint_round_trip_and_mismatch(tmp_path: Path) -> None:
    theta = np.random.default_rng(2).normal(size=12)
    strategy = TimeBlendingStrategy(3, 4, 2.5, theta=theta)
    path = tmp_path / "blend_time.pt"
    strategy.save(path)
    loaded = TimeBlendingStrategy.load(path, n_primitives=3)
    t = np.linspace(0.0, 3.0, 31)
    np.testing.assert_array_equal(loaded.ratios_over(t), strategy.ratios_over(t))
    np.testing.assert_array_equal(loaded.theta, theta)
    with pytest.raises(BlendingCheckpointError, match="blends 3 primitives, expected 2"):
        TimeBlendingStrategy.load(path, n_primitives=2)
    with pytest.raises(BlendingCheckpointError, match="n_bases=4, this strategy has n_bases=5"):
        TimeBlendingStrategy(3, 5, 2.5).load_state_dict(torch.load(path, weights_only=True))


def test_policy_rejects_wrong_number_of_primitives() -> None:
    with pytest.raises(ValueError, match="blends 3"):
        BlendedPolicy([SpringPrimitive(np.zeros(3))], TimeBlendingStrategy(3, 2, 1.0))


def test_dmp_adapter_satisfies_protocol() -> None:
    """:class:`DMPPrimitive` over the real DMP: x / y0 go to the DMP's state, φ from s_t."""
    dmp_mod = pytest.importorskip("pbhw.policy.dmp")
    skills = pytest.importorskip("pbhw.policy.skill_spec").SKILLS
    dmp = dmp_mod.DMP(skills["contact"])
    dmp.reset(np.zeros(3))
    prim = DMPPrimitive(dmp)
    assert isinstance(prim, BlendablePrimitive)
    assert prim.tau == dmp.tau and prim.x == 1.0
    policy = BlendedPolicy([prim, SpringPrimitive(np.array([0.1, 0.0, 0.0]))], TimeBlendingStrategy(2, 2, 1.0))
    y = np.array([0.4, 0.0, 0.3])
    policy.reset(y)
    np.testing.assert_array_equal(dmp.state.y0, y)
    state = BlendingState(0.0)
    step = policy.step(0.0, y, np.zeros(3), state, 0.01)
    np.testing.assert_allclose(
        step.primitive_accelerations[0], dmp.acceleration(dmp.phi_from_state(state), y, np.zeros(3))
    )
    assert dmp.state.x == pytest.approx(np.exp(-0.5 * dmp.tau * 0.01))


def test_the_closing_speed_entry_is_what_the_hand_over_rule_reads_at_any_call_rate() -> None:
    """With ``closing_window_s`` the observation ends with |d^n|'s closing speed over the window,
    the same asked every 10 ms (evaluation) or every 0.1 s (a training decision); unknown (1 m/s)
    before half a window of sightings and while d^n is lost; reset clears it; the artifact
    keeps the window."""

    def state(t_s: float, dn_m: float | None) -> BlendingState:
        s = BlendingState(t_s)
        if dn_m is not None:
            s.entries["d_n"] = Entry(np.array([0.0, dn_m * 0.6, -dn_m * 0.8]), 0.0, True)
        return s

    dn = lambda t: 0.20 - 0.05 * t if t < 1.0 else 0.15  # noqa: E731  closing at 5 cm/s, then still
    for every in (1, 10):
        observe = BlendObservation(closing_window_s=0.1)
        assert observe.size() == BlendingState.size() + 1
        out = {k: observe(state(k * 0.01, dn(k * 0.01)))[-1] for k in range(0, 150, every)}
        assert out[0] == 1.0  # one sighting: unknown
        np.testing.assert_allclose([out[k] for k in (20, 50, 90)], 0.05, atol=1e-9)
        np.testing.assert_allclose([out[k] for k in (120, 140)], 0.0, atol=1e-12)
    assert observe(state(1.5, None))[-1] == 1.0  # lost: unknown
    observe.reset()
    assert observe(state(1.6, 0.15))[-1] == 1.0
    np.testing.assert_array_equal(observe(state(1.7, 0.15))[:-1], state(1.7, 0.15).vector(observe.mask))
    strategy = StateBlendingStrategy.create(n_primitives=2, seed=1, closing_window_s=0.1)
    assert strategy.state_dim == BlendingState.size() + 1 and strategy.state_dict()["closing_window_s"] == 0.1
    with pytest.raises(ConfigError, match=r"closing_window_s.*\[0, 1\]"):
        BlendObservation(closing_window_s=-0.1)
