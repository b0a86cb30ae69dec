"""SAC for the state-dependent blending strategy: exact squashed log-probabilities, seeding,
checkpoints, and the contextual toy where the state says which primitive pays."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from pbhw.learning.sac import SAC, ReplayBuffer, SACConfig
from pbhw.policy.blending_checkpoint import BlendingCheckpointError
from pbhw.policy.state_blending import StateBlendingStrategy
from pbhw.samples import FloatArray
from pbhw.sensing.blending_state import AblationMask

torch.set_num_threads(1)

M = 3


class ContextToy:
    """One-step episodes: the state is one-hot(c) plus N(0, noise²) noise for a random context
    c ∈ {0..M−1}; the reward is the blend ratio given to primitive c (in [0, 1])."""

    def __init__(self, noise: float = 0.1, seed: int = 0) -> None:
        self.noise = noise
        self.rng = np.random.default_rng(seed)
        self.context = 0

    def observe(self, context: int) -> FloatArray:
        out: FloatArray = np.eye(M)[context] + self.noise * self.rng.standard_normal(M)
        return out

    def reset(self) -> FloatArray:
        self.context = int(self.rng.integers(M))
        return self.observe(self.context)

    def step(self, ratios: FloatArray) -> tuple[FloatArray, float, bool]:
        assert ratios.shape == (M,) and abs(ratios.sum() - 1.0) < 1e-9 and np.all(ratios >= 0)
        return self.observe(self.context), float(ratios[self.context]), True


def _toy_config(seed: int = 0) -> SACConfig:
    return SACConfig(seed=seed, batch_size=128, lr_actor=1e-3, lr_critic=1e-3, lr_alpha=1e-3)


STEPS = 500


@pytest.fixture(scope="module")
def trained() -> tuple[SAC, float]:
    agent = SAC(M, M, _toy_config(0))
    t0 = time.perf_counter()
    stats = agent.train(ContextToy(seed=0), STEPS, start_steps=100, update_after=100)
    wall = time.perf_counter() - t0
    assert stats.env_steps == STEPS and stats.updates == STEPS - 99 and stats.episodes == STEPS
    return agent, wall


def test_sac_learns_contextual_toy(trained: tuple[SAC, float]) -> None:
    """> 0.9 of the blend on the paying primitive, for every context (noisy states too)."""
    agent, wall = trained
    strategy = agent.strategy()
    probe = ContextToy(seed=123)
    per_context = []
    for c in range(M):
        r = np.array([strategy.ratios(0.0, probe.observe(c)) for _ in range(50)])
        np.testing.assert_allclose(r.sum(axis=1), 1.0, atol=1e-12)
        per_context.append(r[:, c].min())
        assert r[:, c].min() > 0.9, (c, r[:, c].min())
    print(
        f"\nSAC toy: {STEPS} env steps, {agent.updates} updates, {wall:.1f} s; "
        f"min blend on paying primitive per context {np.round(per_context, 4).tolist()}, alpha {agent.alpha:.3f}"
    )


def test_squashed_log_prob_is_exact() -> None:
    """log π(a|s) equals the density of tanh(N(μ, σ)) from torch.distributions."""
    agent = SAC(4, M, SACConfig(seed=1, hidden=32))
    obs = torch.randn(64, 4, generator=torch.Generator().manual_seed(0))
    a, logp = agent.actor.sample(obs, torch.Generator().manual_seed(1))
    assert a.shape == (64, M) and logp.shape == (64,)
    assert bool(torch.all(a.abs() < 1.0))
    mean, log_std = agent.actor(obs)
    a64 = a.double().clamp(-1 + 1e-6, 1 - 1e-6)
    ref = (
        torch.distributions.TransformedDistribution(
            torch.distributions.Normal(mean.double(), log_std.exp().double()), [torch.distributions.TanhTransform()]
        )
        .log_prob(a64)
        .sum(-1)
    )
    np.testing.assert_allclose(logp.detach().numpy(), ref.detach().numpy(), rtol=1e-3, atol=1e-3)


def test_seeded_runs_are_identical() -> None:
    def run() -> tuple[FloatArray, float]:
        agent = SAC(M, M, SACConfig(seed=5, hidden=32, batch_size=16))
        agent.train(ContextToy(seed=5), 60, start_steps=20, update_after=20)
        return agent.act(np.eye(M)[1]), agent.alpha

    (a1, al1), (a2, al2) = run(), run()
    np.testing.assert_array_equal(a1, a2)
    assert al1 == al2
    torch.manual_seed(0)
    g = torch.rand(1)
    SAC(M, M, SACConfig(seed=9, hidden=8))
    torch.manual_seed(0)
    assert torch.equal(torch.rand(1), g)  # construction leaves the global RNG alone


def test_target_networks_follow_by_polyak() -> None:
    agent = SAC(M, M, SACConfig(seed=2, hidden=16, batch_size=8, polyak_tau=0.1))
    env = ContextToy(seed=2)
    for _ in range(16):
        obs = env.reset()
        a = agent.random_action()
        nxt, r, done = env.step(agent.ratios(a))
        agent.buffer.add(obs, a, r, nxt, done)
    before = [p.clone() for p in agent.q1_target.parameters()]
    agent.update()
    for p_t, p_old, p in zip(agent.q1_target.parameters(), before, agent.q1.parameters(), strict=True):
        torch.testing.assert_close(p_t, 0.9 * p_old + 0.1 * p)
    assert not any(p.requires_grad for p in agent.q1_target.parameters())
    assert agent.target_entropy == -M


def test_replay_buffer_wraps() -> None:
    buf = ReplayBuffer(2, M, capacity=4, seed=0)
    for i in range(6):
        buf.add(np.full(2, i), np.zeros(M), float(i), np.full(2, i + 1), i % 2 == 0)
    assert len(buf) == 4
    assert sorted(buf.reward.tolist()) == [2.0, 3.0, 4.0, 5.0]
    obs, act, rew, nxt, done = buf.sample(32)
    assert obs.shape == (32, 2) and act.shape == (32, M) and rew.shape == (32,)
    torch.testing.assert_close(nxt[:, 0], obs[:, 0] + 1)
    torch.testing.assert_close(done, (rew.long() % 2 == 0).float())


def test_sac_checkpoint_round_trip(tmp_path: Path, trained: tuple[SAC, float]) -> None:
    agent, _ = trained
    path = tmp_path / "sac.pt"
    agent.save(path)
    loaded = SAC.load(path)
    states = np.random.default_rng(0).normal(size=(10, M))
    for s in states:
        np.testing.assert_array_equal(loaded.act(s, deterministic=True), agent.act(s, deterministic=True))
    assert loaded.alpha == agent.alpha and loaded.updates == agent.updates
    for a, b in zip(loaded.q2_target.parameters(), agent.q2_target.parameters(), strict=True):
        assert torch.equal(a, b)
    # The strategy alone, as shipped for evaluation.
    spath = tmp_path / "strategy.pt"
    agent.strategy().save(spath)
    strategy = StateBlendingStrategy.load(spath, state_dim=M, n_primitives=M)
    for s in states:
        np.testing.assert_array_equal(strategy.ratios(0.0, s), agent.strategy().ratios(0.0, s))
    # Mismatches.
    with pytest.raises(BlendingCheckpointError, match="state_dim"):
        SAC(M + 1, M, _toy_config()).load_state_dict(torch.load(path, weights_only=True))
    with pytest.raises(BlendingCheckpointError, match="n_primitives"):
        SAC(M, M + 1, _toy_config()).load_state_dict(torch.load(path, weights_only=True))
    with pytest.raises(BlendingCheckpointError, match="mask"):
        SAC(M, M, _toy_config(), mask=AblationMask.parse("-f_c")).load_state_dict(torch.load(path, weights_only=True))
    with pytest.raises(BlendingCheckpointError, match="not a SAC checkpoint"):
        SAC.load(spath)


def test_logit_scale_lets_one_primitive_dominate() -> None:
    agent = SAC(M, M, SACConfig(hidden=8))
    assert agent.ratios(np.array([0.3, -0.3, -0.3]))[0] > 0.9
    assert math.isclose(float(agent.ratios(np.zeros(M)).sum()), 1.0)
