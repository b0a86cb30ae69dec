"""Soft Actor-Critic (Haarnoja et al. 2018, with automatic entropy temperature) for the
state-dependent blending strategy (paper section III-D).

* Actor: :class:`pbhw.policy.state_blending.BlendActor`, a tanh-squashed Gaussian over R^M (M primitives);
  its deterministic mode is :class:`pbhw.policy.state_blending.StateBlendingStrategy`.
* Critics: twin Q networks Q_i(s, a) (two hidden layers of 256, ReLU) with Polyak-averaged
  target copies; the soft target is r + γ(1 − done)(min_i Q'_i(s', a') − α log π(a'|s')).
* Temperature: α = exp(log α), tuned so the policy's entropy tracks ``target_entropy``
  (default −M).

**Where the softmax goes.** The agent's action is the squashed sample a ∈ (-1, 1)^M, and that
is what the replay buffer stores and the critics score; its log-density (Gaussian minus the
tanh Jacobian) is exact. The mapping to blend ratios, β = softmax(k·a)
(:func:`pbhw.policy.blending.action_to_ratios`), is applied *inside the environment*: the training
loop (:meth:`SAC.train`) hands β to the environment, and to the agent the softmax is part of
the environment's dynamics. Putting the softmax in the agent instead would leave a density on
the simplex that the change-of-variables formula does not give (softmax is many-to-one), and
the entropy term would be wrong.

Everything runs on the CPU in float32 and is seeded: the networks' initialisation, the
exploration noise and the replay sampling each draw from their own generator, so the same seed
and the same environment give the same run, and the global RNGs are left alone.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn

from pbhw.errors import InvalidArgumentError
from pbhw.policy.blending import DEFAULT_LOGIT_SCALE, action_to_ratios
from pbhw.policy.blending_checkpoint import BlendingCheckpointError
from pbhw.policy.state_blending import BlendActor, StateBlendingStrategy
from pbhw.samples import FloatArray
from pbhw.sensing.blending_state import AblationMask

__all__ = ["SAC", "BlendEnv", "QNetwork", "ReplayBuffer", "SACConfig", "TrainStats"]

_SAC_FORMAT = "pbhw.sac/1"
_BUFFER_FIELDS = ("obs", "action", "reward", "next_obs", "done")


class BlendEnv(Protocol):
    """An environment whose control input is the blend ratios β (M,) (≥ 0, summing to 1)."""

    def reset(self) -> FloatArray:
        """Start an episode; the first state s_0 (D,)."""
        ...

    def step(self, ratios: FloatArray) -> tuple[FloatArray, float, bool]:
        """Apply β for one policy step: (s_{t+1} (D,), reward, episode over).

        ``episode over`` means a terminal state (no bootstrapping); an environment with a time
        limit that is not part of the task should instead report False and let the caller reset.
        """
        ...


@dataclass
class SACConfig:
    """Hyper-parameters (defaults: the SAC paper's, except the replay size).

    Attributes:
        hidden: Units in each of the two hidden layers of actor and critics.
        gamma: Discount per policy step [-].
        polyak_tau: Target update rate, θ' ← (1 − τ) θ' + τ θ [-].
        lr_actor, lr_critic, lr_alpha: Adam step sizes.
        batch_size: Transitions per update.
        buffer_size: Replay capacity [transitions].
        init_alpha: Initial temperature α.
        target_entropy: Entropy target [nats]; None means −M.
        logit_scale: k in β = softmax(k·a) (see :func:`pbhw.policy.blending.action_to_ratios`).
        seed: Seeds initialisation, exploration and replay sampling.
    """

    hidden: int = 256
    gamma: float = 0.99
    polyak_tau: float = 0.005
    lr_actor: float = 3e-4
    lr_critic: float = 3e-4
    lr_alpha: float = 3e-4
    batch_size: int = 256
    buffer_size: int = 100_000
    init_alpha: float = 0.2
    target_entropy: float | None = None
    logit_scale: float = DEFAULT_LOGIT_SCALE
    seed: int = 0


class ReplayBuffer:
    """Fixed-capacity FIFO of transitions (s, a, r, s', done), sampled uniformly (seeded).

    Args:
        state_dim: D.
        action_dim: M.
        capacity: Maximum transitions kept; the oldest are overwritten.
        seed: Seed of the sampling generator.
    """

    def __init__(self, state_dim: int, action_dim: int, capacity: int, seed: int = 0) -> None:
        if capacity < 1:
            raise InvalidArgumentError(f"capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self.obs = np.zeros((capacity, state_dim), dtype=np.float32)
        self.action = np.zeros((capacity, action_dim), dtype=np.float32)
        self.reward = np.zeros(capacity, dtype=np.float32)
        self.next_obs = np.zeros((capacity, state_dim), dtype=np.float32)
        self.done = np.zeros(capacity, dtype=np.float32)
        self._next = 0
        self._size = 0
        self._rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return self._size

    def add(self, obs: FloatArray, action: FloatArray, reward: float, next_obs: FloatArray, done: bool) -> None:
        """Store one transition; ``action`` is the squashed action a (M,), not the ratios."""
        i = self._next
        self.obs[i] = obs
        self.action[i] = action
        self.reward[i] = reward
        self.next_obs[i] = next_obs
        self.done[i] = float(done)
        self._next = (i + 1) % self.capacity
        self._size = min(self._size + 1, self.capacity)

    def state_dict(self) -> dict[str, Any]:
        """The stored transitions, write position and sampler state (tensors, numbers and a
        JSON-able dict; loadable with ``weights_only=True``), to resume learning exactly."""
        n = self._size
        return {
            "capacity": self.capacity,
            "next": self._next,
            "size": n,
            **{k: torch.from_numpy(getattr(self, k)[:n].copy()) for k in _BUFFER_FIELDS},
            "rng": self._rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Inverse of :meth:`state_dict`; the capacity and array widths must match."""
        if int(state["capacity"]) != self.capacity:
            raise BlendingCheckpointError(f"replay buffer capacity {state['capacity']}, this one {self.capacity}")
        n = int(state["size"])
        for k in _BUFFER_FIELDS:
            arr = np.asarray(state[k], dtype=np.float32)
            if arr.shape[1:] != getattr(self, k).shape[1:]:
                raise BlendingCheckpointError(f"replay buffer field {k} has shape {arr.shape}")
            getattr(self, k)[:n] = arr
        self._size, self._next = n, int(state["next"])
        self._rng.bit_generator.state = state["rng"]

    def sample(self, batch_size: int) -> tuple[torch.Tensor, ...]:
        """(s (B, D), a (B, M), r (B,), s' (B, D), done (B,)) as float32 tensors."""
        if self._size == 0:
            raise InvalidArgumentError("the replay buffer is empty")
        idx = self._rng.integers(0, self._size, size=batch_size)
        return tuple(
            torch.from_numpy(arr[idx]) for arr in (self.obs, self.action, self.reward, self.next_obs, self.done)
        )


class QNetwork(nn.Module):
    """Q(s, a): [normalised s, a] → two hidden layers (ReLU) → scalar; (B, D), (B, M) → (B,)."""

    def __init__(self, state_dim: int, action_dim: int, hidden: int = 256) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(state_dim + action_dim, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, 1),
        )

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.net(torch.cat([obs, action], dim=-1)).squeeze(-1)
        return out


@dataclass(frozen=True)
class TrainStats:
    """Summary of :meth:`SAC.train`: environment steps, gradient updates, episodes finished,
    mean return of the last 10 % of episodes, final temperature and wall time [s]."""

    env_steps: int
    updates: int
    episodes: int
    mean_recent_return: float
    alpha: float
    wall_s: float


class SAC:
    """SAC over blend actions for a state of size D and M primitives (see the module docstring).

    Args:
        state_dim: D, the length of s_t.
        n_primitives: M.
        config: Hyper-parameters (seeded by ``config.seed``).
        mask: The ablation mask the state was assembled with; recorded in the strategy.
    """

    def __init__(
        self, state_dim: int, n_primitives: int, config: SACConfig | None = None, mask: AblationMask | None = None
    ) -> None:
        self.config = cfg = config or SACConfig()
        self.state_dim = int(state_dim)
        self.n_primitives = int(n_primitives)
        self.mask = mask or AblationMask()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            self.actor = BlendActor(state_dim, n_primitives, cfg.hidden, cfg.logit_scale)
            self.q1 = QNetwork(state_dim, n_primitives, cfg.hidden)
            self.q2 = QNetwork(state_dim, n_primitives, cfg.hidden)
        self.q1_target = copy.deepcopy(self.q1).requires_grad_(False)
        self.q2_target = copy.deepcopy(self.q2).requires_grad_(False)
        self.log_alpha = torch.tensor(math.log(cfg.init_alpha), requires_grad=True)
        self.target_entropy = float(cfg.target_entropy if cfg.target_entropy is not None else -n_primitives)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr_actor)
        self.critic_opt = torch.optim.Adam([*self.q1.parameters(), *self.q2.parameters()], lr=cfg.lr_critic)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.lr_alpha)
        self.buffer = ReplayBuffer(state_dim, n_primitives, cfg.buffer_size, seed=cfg.seed + 1)
        self._gen = torch.Generator().manual_seed(cfg.seed + 2)
        self._np_rng = np.random.default_rng(cfg.seed + 3)
        self.updates = 0

    @property
    def alpha(self) -> float:
        """The current temperature α."""
        return float(self.log_alpha.detach().exp())

    def strategy(self) -> StateBlendingStrategy:
        """The deterministic blending strategy; it shares the actor (it follows training)."""
        return StateBlendingStrategy(self.actor, self.mask)

    def set_normalization(self, offset: FloatArray, scale: FloatArray) -> None:
        """Feed states to all networks as (s − offset) / scale (D,) (see BlendActor)."""
        self.actor.set_normalization(offset, scale)

    # acting --------------------------------------------------------------------------

    def act(self, obs: FloatArray, deterministic: bool = False) -> FloatArray:
        """The squashed action a (M,) ∈ (-1, 1)^M for state ``obs`` (D,): a sample, or tanh(μ)."""
        o = torch.as_tensor(np.asarray(obs, dtype=np.float32))[None]
        with torch.no_grad():
            a = self.actor.deterministic(o) if deterministic else self.actor.sample(o, self._gen)[0]
        out: FloatArray = a[0].double().numpy()
        return out

    def random_action(self) -> FloatArray:
        """A uniform action in [-1, 1]^M (warm-up exploration, seeded)."""
        out: FloatArray = self._np_rng.uniform(-1.0, 1.0, self.n_primitives)
        return out

    def ratios(self, action: FloatArray) -> FloatArray:
        """The environment-side mapping β = softmax(k·a) (M,)."""
        return action_to_ratios(action, self.actor.logit_scale)

    # learning ------------------------------------------------------------------------

    def update(self, update_actor: bool = True) -> dict[str, float]:
        """One gradient step of critics, actor and temperature, then the Polyak update.

        ``update_actor=False`` steps the critics (and their targets) only: a warm-up that fits
        Q to the buffer before it steers an actor initialised otherwise (e.g. by imitation).
        Returns the losses and α as floats (critic, actor, alpha, entropy estimate)."""
        cfg = self.config
        obs, act, rew, nxt, done = self.buffer.sample(cfg.batch_size)
        alpha = self.log_alpha.exp().detach()
        n_obs, n_nxt = self.actor.normalize(obs), self.actor.normalize(nxt)

        with torch.no_grad():
            a2, logp2 = self.actor.sample(nxt, self._gen)
            q_next = torch.min(self.q1_target(n_nxt, a2), self.q2_target(n_nxt, a2)) - alpha * logp2
            target = rew + cfg.gamma * (1.0 - done) * q_next
        critic_loss = 0.5 * (
            (self.q1(n_obs, act) - target).pow(2).mean() + (self.q2(n_obs, act) - target).pow(2).mean()
        )
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()

        a_new, logp = self.actor.sample(obs, self._gen)
        q_new = torch.min(self.q1(n_obs, a_new), self.q2(n_obs, a_new))
        actor_loss = (alpha * logp - q_new).mean()
        alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        if update_actor:
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            self.actor_opt.step()
            # The actor step also left gradients on the critics; they are cleared by the next
            # critic step's zero_grad before they could be applied.
            self.alpha_opt.zero_grad(set_to_none=True)
            alpha_loss.backward()
            self.alpha_opt.step()

        with torch.no_grad():
            for net, tgt in ((self.q1, self.q1_target), (self.q2, self.q2_target)):
                for p, p_t in zip(net.parameters(), tgt.parameters(), strict=True):
                    p_t.mul_(1.0 - cfg.polyak_tau).add_(p, alpha=cfg.polyak_tau)
        self.updates += 1
        return {
            "critic_loss": critic_loss.item(),
            "actor_loss": actor_loss.item(),
            "alpha_loss": alpha_loss.item(),
            "alpha": alpha.item(),
            "entropy": -logp.detach().mean().item(),
        }

    def train(
        self,
        env: BlendEnv,
        total_steps: int,
        start_steps: int = 256,
        update_after: int = 256,
        updates_per_step: int = 1,
        max_episode_steps: int | None = None,
        callback: Callable[[int, dict[str, float]], None] | None = None,
    ) -> TrainStats:
        """Interact with ``env`` for ``total_steps`` policy steps, learning as it goes.

        The first ``start_steps`` actions are uniform in [-1, 1]^M; updates start once the
        buffer holds ``update_after`` transitions, ``updates_per_step`` per step. Each action a
        goes to the environment as β = softmax(k·a); the buffer stores a. An episode that runs
        ``max_episode_steps`` without terminating is cut (and bootstrapped: it is not terminal).
        ``callback(step, info)`` sees the last update's losses after each step.
        """
        t0 = time.perf_counter()
        obs = env.reset()
        ep_return, ep_len = 0.0, 0
        returns: list[float] = []
        info: dict[str, float] = {}
        for step in range(total_steps):
            action = self.random_action() if step < start_steps else self.act(obs)
            nxt, reward, done = env.step(self.ratios(action))
            self.buffer.add(obs, action, reward, nxt, done)
            ep_return += float(reward)
            ep_len += 1
            obs = nxt
            if done or (max_episode_steps is not None and ep_len >= max_episode_steps):
                returns.append(ep_return)
                obs = env.reset()
                ep_return, ep_len = 0.0, 0
            if len(self.buffer) >= update_after:
                for _ in range(updates_per_step):
                    info = self.update()
            if callback is not None:
                callback(step, info)
        recent = returns[-max(1, len(returns) // 10) :] if returns else [float("nan")]
        return TrainStats(
            env_steps=total_steps,
            updates=self.updates,
            episodes=len(returns),
            mean_recent_return=float(np.mean(recent)),
            alpha=self.alpha,
            wall_s=time.perf_counter() - t0,
        )

    # checkpoints ---------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume learning except the replay buffer; loadable with
        ``torch.load(..., weights_only=True)``."""
        return {
            "format": _SAC_FORMAT,
            "state_dim": self.state_dim,
            "n_primitives": self.n_primitives,
            "mask": str(self.mask),
            "config": asdict(self.config),
            "updates": self.updates,
            "actor": self.actor.state_dict(),
            "q1": self.q1.state_dict(),
            "q2": self.q2.state_dict(),
            "q1_target": self.q1_target.state_dict(),
            "q2_target": self.q2_target.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "alpha_opt": self.alpha_opt.state_dict(),
            "noise_rng": self._gen.get_state(),
            "np_rng": self._np_rng.bit_generator.state,
        }

    def save(self, path: str | Path) -> None:
        """Write :meth:`state_dict` to ``path``. The strategy alone: ``self.strategy().save``."""
        torch.save(self.state_dict(), Path(path))

    def load_state_dict(self, ckpt: dict[str, Any], *, source: str = "checkpoint") -> None:
        """Resume from ``ckpt``; D, M, the width and the mask must match."""
        if ckpt.get("format") != _SAC_FORMAT:
            raise BlendingCheckpointError(
                f"{source}: checkpoint format {ckpt.get('format')!r}, expected {_SAC_FORMAT!r}"
            )
        mine = {"state_dim": self.state_dim, "n_primitives": self.n_primitives, "mask": str(self.mask)}
        for key, want in mine.items():
            if ckpt.get(key) != want:
                raise BlendingCheckpointError(
                    f"{source}: SAC checkpoint has {key}={ckpt.get(key)!r}, this agent {want!r}"
                )
        hidden = ckpt.get("config", {}).get("hidden")
        if hidden != self.config.hidden:
            raise BlendingCheckpointError(
                f"{source}: SAC checkpoint has hidden={hidden}, this agent {self.config.hidden}"
            )
        self.actor.load_state_dict(ckpt["actor"])
        for name in ("q1", "q2", "q1_target", "q2_target"):
            getattr(self, name).load_state_dict(ckpt[name])
        with torch.no_grad():
            self.log_alpha.copy_(ckpt["log_alpha"])
        self.actor_opt.load_state_dict(ckpt["actor_opt"])
        self.critic_opt.load_state_dict(ckpt["critic_opt"])
        self.alpha_opt.load_state_dict(ckpt["alpha_opt"])
        self.updates = int(ckpt["updates"])
        if "noise_rng" in ckpt:  # exploration and target-noise streams continue where they were
            self._gen.set_state(ckpt["noise_rng"])
            self._np_rng.bit_generator.state = ckpt["np_rng"]

    @classmethod
    def load(cls, path: str | Path) -> SAC:
        """An agent rebuilt from a :meth:`save` checkpoint (its config and mask included)."""
        try:
            ckpt = torch.load(Path(path), map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise
        except Exception as exc:
            raise BlendingCheckpointError(f"{path}: not a readable SAC checkpoint ({exc})") from exc
        if not isinstance(ckpt, dict) or ckpt.get("format") != _SAC_FORMAT:
            raise BlendingCheckpointError(f"{path}: not a SAC checkpoint")
        agent = cls(
            int(ckpt["state_dim"]),
            int(ckpt["n_primitives"]),
            SACConfig(**ckpt["config"]),
            AblationMask.parse(str(ckpt["mask"])),
        )
        agent.load_state_dict(ckpt, source=str(path))
        return agent
