"""Training the two blending strategies over fixed skills (paper section III-D).

Both learners run their episodes through the evaluation's trial protocol
(:class:`pbhw.learning.training_episode.EpisodeRunner` with a
:class:`pbhw.policy.blend_policy.BlendPolicy`), checkpoint after every episode and resume from it
bit for bit, and record a :class:`~pbhw.learning.training_curve.TrainingCurve`.

* **time-dependent** (:func:`train_time_blending`, eq. 4): episodic REPS over θ (L·M values)
  on the episode return, from the sequential prior (:func:`sequential_theta`: baseline 1's
  schedule as logits);
* **state-dependent** (:func:`train_state_blending`, eq. 5): SAC on s_t through
  :class:`TrialBlendEnv` (a trial per episode, the ratios asked every ``decision_every``
  policy steps), its actor first fitted to a teacher's ratios (a time strategy or
  :class:`pbhw.policy.handover_rule.HandoverRule`), with a behaviour-cloning anchor after every
  SAC update and the teacher's states varied plane by plane (:func:`geometry_augmented`).

How it works in full and why the defaults are what they are: docs/training.md and
docs/experiments.md.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pbhw.errors import ConfigError, PbhwError
from pbhw.evaluation.protocol import TrialInterruptedError
from pbhw.learning.reps import REPS
from pbhw.learning.sac import SAC, SACConfig
from pbhw.learning.training_curve import TrainingCurve, read_checkpoint, write_checkpoint
from pbhw.learning.training_episode import EpisodeResult, EpisodeRunner, StepReward
from pbhw.policy.blend_policy import BlendPolicy
from pbhw.policy.blending import BlendingStrategy, StateBlendingStrategy, TimeBlendingStrategy
from pbhw.policy.dmp import DMP
from pbhw.policy.handover_rule import HandoverRuleConfig
from pbhw.samples import FloatArray
from pbhw.sensing.blending_state import AblationMask, BlendingState, BlendObservation

__all__ = [
    "Progress",
    "StateBlendConfig",
    "TimeBlendConfig",
    "TrainedBlend",
    "TrialBlendEnv",
    "ratios_to_action",
    "run_reps",
    "sequential_theta",
    "time_strategy",
    "train_state_blending",
    "train_time_blending",
]

Progress = Callable[[int, int, EpisodeResult | None], None]
"""Called as (episodes done, episodes total, last result) after every episode."""


@dataclass
class TrainedBlend:
    """What a blending trainer returns: the policy, its curve and summary figures."""

    policy: BlendPolicy
    curve: TrainingCurve
    episodes: int
    wall_s: float
    extra: dict[str, Any] = field(default_factory=dict)


def _no_progress(done: int, total: int, result: EpisodeResult | None) -> None:
    return None


# --------------------------------------------------------------------------- time blending


def sequential_theta(strategy: TimeBlendingStrategy, durations_s: Sequence[float], prior_logit: float) -> FloatArray:
    """θ (L·M,) that reproduces a fixed schedule: at basis centre c_l the skill m whose slot
    [Σ_{<m} T, Σ_{≤m} T) holds c_l (the last skill beyond the end) gets ``prior_logit``."""
    if len(durations_s) != strategy.n_primitives:
        raise ConfigError("train.durations", f"{len(durations_s)} durations for {strategy.n_primitives} skills")
    ends = np.cumsum(np.asarray(durations_s, dtype=float))
    theta = np.zeros((strategy.n_bases, strategy.n_primitives))
    for i_basis, c in enumerate(strategy.centres_s):
        m = min(int(np.searchsorted(ends, c, side="right")), strategy.n_primitives - 1)
        theta[i_basis, m] = prior_logit
    return theta.reshape(-1)


@dataclass(frozen=True)
class TimeBlendConfig:
    """REPS over the time-blending parameters.

    Measured figures for the defaults below and the alternatives tried: docs/experiments.md,
    section "Training the shipped policies: what was tried".

    Attributes:
        n_bases: L, time bases over the schedule.
        iterations: REPS updates.
        samples: Episodes per update.
        epsilon: KL bound per update [nats].
        init_std: Initial search standard deviation of every θ_{l,m}.
        min_std: Floor of the search standard deviation.
        prior_logit: Logit of the scheduled skill in the initial mean (:func:`sequential_theta`).
            It must be sharp (a few % of another skill's output starts the press off the tab),
            and the search is kept local (σ 0.5, ε 0.3, batches of 8).
        horizon_scale: The bases span this multiple of the summed skill durations.
        reach_path_fraction: The prior's schedule hands over from reach when the
            demonstrations' reach had covered this fraction of its path
            (:func:`pbhw.learning.skill_fitting.mean_path_time_s`; 1: at its demonstrated end, 2.17 s on
            open_cap, of which the last half second is still; the other skills keep their
            demonstrated durations). Handing over at the demonstrated end made the trained blend
            slower than baseline 1; the default, 0.5, goes with a shorter adjust and contact
            (``contact_scale``).
        adjust_scale: The prior's schedule holds adjust this multiple of its demonstrated
            duration (1: as demonstrated, 1.49 s on open_cap).
        contact_scale: The same for contact (0.71 s on open_cap). The defaults (reach at 0.5 of
            its path, adjust 0.84, contact 0.42: 1.06 / 1.25 / 0.30 s on open_cap) hand contact
            over before the touch, so the transfers' final skills start above the object and
            need their own search in this chain (:data:`pbhw.cli.train.REFINED_IN_CHAIN`).
    """

    n_bases: int = 16
    iterations: int = 8
    samples: int = 8
    epsilon: float = 0.3
    init_std: float = 0.5
    min_std: float = 0.05
    prior_logit: float = 8.0
    horizon_scale: float = 1.0
    reach_path_fraction: float = 0.5
    adjust_scale: float = 0.84
    contact_scale: float = 0.42

    def __post_init__(self) -> None:
        if self.n_bases < 1 or self.iterations < 1 or self.samples < 2:
            raise ConfigError("train.blend-time", "need n_bases >= 1, iterations >= 1 and samples >= 2")
        if not 0.0 < self.reach_path_fraction <= 1.0:
            raise ConfigError(
                "train.blend-time.reach_path_fraction", f"must be in (0, 1], got {self.reach_path_fraction}"
            )
        for name in ("adjust_scale", "contact_scale"):
            if not 0.0 < getattr(self, name) <= 4.0:
                raise ConfigError(f"train.blend-time.{name}", f"must be in (0, 4], got {getattr(self, name)}")


def time_strategy(durations_s: Sequence[float], cfg: TimeBlendConfig) -> TimeBlendingStrategy:
    """The time strategy over the schedule of ``durations_s`` [s], at its sequential prior."""
    horizon = float(np.sum(durations_s)) * cfg.horizon_scale
    strategy = TimeBlendingStrategy(len(durations_s), cfg.n_bases, horizon)
    strategy.theta = sequential_theta(strategy, durations_s, cfg.prior_logit)
    return strategy


def run_reps(
    kind: str,
    task: str,
    policy: BlendPolicy,
    apply: Callable[[FloatArray], None],
    reps: REPS,
    iterations: int,
    samples: int,
    runner: EpisodeRunner,
    *,
    config: Mapping[str, Any] | None = None,
    checkpoint: str | Path | None = None,
    resume: bool = False,
    progress: Progress = _no_progress,
) -> TrainedBlend:
    """Episodic REPS over whatever ``apply(θ)`` sets in ``policy``: ``iterations`` updates of
    ``samples`` episodes each, episode ``i·samples + j`` (iteration i, sample j) being trial
    index ``i·samples + j`` of ``runner``. The JSON ``checkpoint`` (kind, task, REPS state, the
    current batch and its returns, the curve) is written after every episode; with ``resume``
    an existing one is continued from its last finished episode, bit for bit. At the end
    ``apply`` gets the search mean."""
    curve = TrainingCurve(kind, task)
    batch: list[list[float]] = []
    returns: list[float] = []
    kls: list[float] = []
    wall0, wall_before = time.perf_counter(), 0.0
    if resume and checkpoint is not None and Path(checkpoint).exists():
        doc = read_checkpoint(checkpoint, kind, task)
        reps = REPS.from_state_dict(doc["reps"])
        curve = TrainingCurve.from_json(doc["curve"])
        batch, returns, kls, wall_before = doc["batch"], doc["returns"], doc["kl"], float(doc["wall_s"])
    total = iterations * samples

    def save() -> None:
        if checkpoint is not None:
            write_checkpoint(
                checkpoint,
                {
                    "kind": kind, "task": task, "config": dict(config or {}), "reps": reps.state_dict(),
                    "curve": curve.to_json(), "batch": batch, "returns": returns, "kl": kls,
                    "wall_s": wall_before + time.perf_counter() - wall0,
                },
            )  # fmt: skip

    def sample(theta: Sequence[float]) -> BlendPolicy:
        apply(np.asarray(theta))
        return policy

    progress(len(curve.rows), total, None)
    while reps.iteration < iterations:
        if not batch:
            batch = reps.ask(samples).tolist()
            returns = []
        first = reps.iteration * samples
        for result, _ in runner.run_batch([(first + j, batch[j]) for j in range(len(returns), samples)], sample):
            returns.append(result.ret)
            curve.add(reps.iteration, result)
            save()
            progress(len(curve.rows), total, result)
        kls.append(reps.tell(np.asarray(batch), np.asarray(returns)).kl)
        batch, returns = [], []
        save()
    apply(reps.mean)
    return TrainedBlend(
        policy, curve, len(curve.rows), wall_before + time.perf_counter() - wall0,
        {"kl_per_update": kls, "final_std_mean": float(np.mean(reps.std)), "reps_iterations": reps.iteration},
    )  # fmt: skip


def train_time_blending(
    task: str,
    dmps: Mapping[str, DMP],
    durations_s: Mapping[str, float],
    runner: EpisodeRunner,
    cfg: TimeBlendConfig | None = None,
    *,
    seed: int = 0,
    checkpoint: str | Path | None = None,
    resume: bool = False,
    progress: Progress = _no_progress,
) -> TrainedBlend:
    """REPS on θ of the time strategy over ``dmps``, from the sequential prior of
    ``durations_s`` (module docstring; episodes, checkpoints and resume as in :func:`run_reps`)."""
    cfg = cfg or TimeBlendConfig()
    strategy = time_strategy([durations_s[s] for s in dmps], cfg)
    policy = BlendPolicy("blend-time", task, dmps, strategy)
    reps = REPS(strategy.theta, cfg.init_std, epsilon=cfg.epsilon, min_std=cfg.min_std, seed=seed)

    def apply(theta: FloatArray) -> None:
        strategy.theta = theta

    return run_reps(
        "blend-time", task, policy, apply, reps, cfg.iterations, cfg.samples, runner,
        config=asdict(cfg), checkpoint=checkpoint, resume=resume, progress=progress,
    )  # fmt: skip


# --------------------------------------------------------------------------- state blending


def ratios_to_action(ratios: FloatArray, logit_scale: float, limit: float = 0.995) -> FloatArray:
    """A squashed action a ∈ (−limit, limit)^M with softmax(k·a) ≈ ``ratios`` (exact while the
    centred log-ratios fit in the box): a = (log β − mean log β) / k, clipped."""
    logr = np.log(np.clip(np.asarray(ratios, dtype=float), 1e-12, 1.0))
    a = (logr - logr.mean()) / logit_scale
    out: FloatArray = np.clip(a, -limit, limit)
    return out


class _AgentRatios(BlendingStrategy):
    """The ratios come from outside (the agent, through :class:`TrialBlendEnv`); every
    ``decision_every`` calls it hands the state to ``exchange`` and holds its answer. With a
    ``teacher`` the teacher's ratios drive the trial at every step instead (the agent side
    still sees each decision, with what the teacher chose there)."""

    def __init__(
        self,
        n_primitives: int,
        decision_every: int,
        exchange: Callable[[float, BlendingState, FloatArray | None], FloatArray],
        observes_phases: bool = False,
    ):
        self._m = n_primitives
        self.observes_phases = observes_phases
        self.decision_every = decision_every
        self.exchange = exchange
        self.teacher: BlendingStrategy | None = None
        self._calls = 0
        self._held: FloatArray = np.full(n_primitives, 1.0 / n_primitives)

    @property
    def n_primitives(self) -> int:
        return self._m

    @property
    def uses_phases(self) -> bool:  # type: ignore[override]
        return self.observes_phases or (self.teacher is not None and self.teacher.uses_phases)

    def reset(self) -> None:
        self._calls = 0
        if self.teacher is not None:
            self.teacher.reset()

    def ratios(self, t_s: float, state: BlendingState | FloatArray | None = None) -> FloatArray:
        if not isinstance(state, BlendingState):
            raise PbhwError("the agent's blending strategy needs the BlendingState s_t")
        taught = None if self.teacher is None else self.teacher.ratios(t_s, state)
        if self._calls % self.decision_every == 0:
            self._held = self.exchange(t_s, state, taught)
        self._calls += 1
        return self._held if taught is None else taught


_STOP = object()


class TrialBlendEnv:
    """:class:`pbhw.learning.sac.BlendEnv` whose episodes are evaluation trials (module docstring).

    :meth:`reset` starts trial ``next_index`` of ``runner`` in a worker thread and returns the
    first decision's s_t (D,) (masked by ``mask``); :meth:`step` hands the ratios to the trial
    and returns the next decision's state, the reward since the last decision and whether the
    trial ended. After an episode, :attr:`last_result` is its
    :class:`~pbhw.learning.training_episode.EpisodeResult` and :attr:`last_t_s` the time [s] into the
    policy phase of the last decision. While :attr:`teacher` is set, it drives the trial at
    every policy step and :attr:`last_taught` holds the ratios it chose at the last decision
    (what :meth:`step` is then handed is not applied).
    """

    def __init__(
        self,
        task: str,
        dmps: Mapping[str, DMP],
        runner: EpisodeRunner,
        decision_every: int = 10,
        mask: AblationMask | None = None,
        first_index: int = 0,
        hold_targets: bool = False,
        phases: bool = False,
        closing_window_s: float = 0.0,
    ) -> None:
        self.task = task
        self.runner = runner
        self.observe = BlendObservation(mask, hold_targets, len(dmps) if phases else 0, closing_window_s)
        self.mask = self.observe.mask
        self.strategy = _AgentRatios(len(dmps), decision_every, self._exchange, self.observe.n_phases > 0)
        self.policy = BlendPolicy("blend-state", task, dmps, self.strategy)
        self.next_index = first_index
        self.last_result: EpisodeResult | None = None
        self.last_t_s = 0.0
        self._to_agent: queue.Queue[tuple[str, Any, float]] = queue.Queue()
        self._to_trial: queue.Queue[Any] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._reward = StepReward(task, runner.reward)
        self._last_obs: FloatArray = np.zeros(self.observe.size())
        self._last_decision_t = 0.0
        self.last_taught: FloatArray | None = None

    @property
    def teacher(self) -> BlendingStrategy | None:
        return self.strategy.teacher

    @teacher.setter
    def teacher(self, strategy: BlendingStrategy | None) -> None:
        if strategy is not None and strategy.n_primitives != self.strategy.n_primitives:
            have = self.strategy.n_primitives
            raise ConfigError("train.blend-state.teacher", f"blends {strategy.n_primitives} skills, not {have}")
        self.strategy.teacher = strategy

    # trial side (worker thread) ---------------------------------------------------------
    def _exchange(self, t_s: float, state: BlendingState, taught: FloatArray | None) -> FloatArray:
        r = self._reward.step(t_s - self._last_decision_t)
        self._last_decision_t = t_s
        self._to_agent.put(("obs", (self.observe(state), t_s, taught), r))
        answer = self._to_trial.get()
        if answer is _STOP:
            raise TrialInterruptedError("training environment closed")
        return np.asarray(answer, dtype=float)

    def _run(self, index: int) -> None:
        try:
            result = self.runner.run(self.policy, index, on_reward=self._reward.observe)
            self._to_agent.put(("done", result, 0.0))
        except BaseException as exc:  # handed to the agent side, re-raised there
            self._to_agent.put(("error", exc, 0.0))

    # agent side -------------------------------------------------------------------------
    def _receive(self) -> tuple[FloatArray, float, bool]:
        kind, payload, r = self._to_agent.get()
        if kind == "obs":
            obs, t_s, taught = payload
            self._last_obs, self.last_t_s, self.last_taught = obs, float(t_s), taught
            return obs, r, False
        self._join()
        if kind == "error":
            raise payload
        self.last_result = payload
        dt = max(0.0, payload.duration_s - self._last_decision_t)
        return self._last_obs, self._reward.final(payload, dt), True

    def reset(self) -> FloatArray:
        """Start the next episode; its first state s_0 (D,)."""
        self.close()
        self._reward = StepReward(self.task, self.runner.reward)
        self._last_decision_t = 0.0
        self.last_result = None
        self.observe.reset()
        index = self.next_index
        self.next_index += 1
        self._thread = threading.Thread(target=self._run, args=(index,), name=f"trial-{index}", daemon=True)
        self._thread.start()
        obs, _, done = self._receive()
        if done:
            cause = self.last_result.cause if self.last_result else "?"
            raise PbhwError(f"training episode {index} ended before its first policy step ({cause})")
        return obs

    def step(self, ratios: FloatArray) -> tuple[FloatArray, float, bool]:
        """Apply β (M,) until the next decision: (s_next (D,), reward, episode over)."""
        self._to_trial.put(np.asarray(ratios, dtype=float))
        return self._receive()

    def _join(self) -> None:
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def close(self) -> None:
        """Stop a trial still running (the arm is braked, its log discarded)."""
        if self._thread is not None and self._thread.is_alive():
            self._to_trial.put(_STOP)
            while self._thread.is_alive():
                try:
                    self._to_agent.get(timeout=0.1)
                except queue.Empty:
                    pass
                else:
                    self._to_trial.put(_STOP)
        self._join()
        self._to_agent = queue.Queue()
        self._to_trial = queue.Queue()


TEACHERS = ("schedule", "rule")
"""The state blend's imitation teachers (:attr:`StateBlendConfig.teacher`)."""


@dataclass(frozen=True)
class StateBlendConfig:
    """SAC over the state-blending network.

    Measured figures for the defaults below and the alternatives tried: docs/experiments.md,
    section "Training the shipped policies: what was tried".

    Attributes:
        teacher_episodes: Rollouts of the teacher for imitation and replay: enough
            that the network sees starts from the cube's low corner.
        episodes: SAC's own episodes after that.
        mask: The entries of s_t the network sees (:meth:`AblationMask.parse`).
        decision_every: Policy steps per agent decision (action repeat).
        bc_steps: Gradient steps of the imitation fit (batch 256).
        bc_lr: Its Adam step size.
        bc_log_std: Exploration log σ the imitation fit sets (the actor's log-σ head bias). Small:
            the task does not forgive a leaky blend (a few % of another skill's output starts
            the press off the tab).
        critic_warmup: Critic-only updates on the teacher's transitions before SAC.
        updates_per_step: SAC updates per agent decision (run after each episode).
        anchor_steps: Imitation steps on the teacher's data after every SAC update (0: none), a
            behaviour-cloning anchor as in TD3+BC: plain SAC from the imitated actor lost the
            teacher's successes.
        teacher: ``"schedule"``: the time strategy at the demonstrated schedule (the entries
            below); ``"rule"``: the hand-over rule in :attr:`rule`
            (:class:`pbhw.policy.handover_rule.HandoverRule`: reach → adjust and adjust → contact on
            d^n, contact → final on contact's phase), run at every policy step of the teacher's
            episodes (with it :attr:`vary_unread` and :attr:`closing_window_s`; ``pbhw train
            --teacher schedule`` turns both off). The rule's network is shipped. It is fast because
            contact hands over at its phase 0.9, before the touch; the breaker's press
            transfers since it ends at a depth below the sensed rocker (its d^n target feature,
            :data:`pbhw.policy.dmp.TURN_BREAKER`).
        teacher_reach_path_fraction: The teacher (the time strategy at its sequential prior)
            hands over from reach when the demonstrations' reach had covered this fraction of its
            path (:func:`pbhw.learning.skill_fitting.mean_path_time_s`; 1: at its demonstrated end; the
            other skills keep their demonstrated durations). At the demonstrated end the arm has
            been still for half a second: s_t no longer changes, and a network taught so learns
            the hand-over from what stays the object's own (d^n's offset from d^f), which does
            not transfer.
        teacher_contact_scale: The teacher holds contact this multiple of its demonstrated
            duration (1: as demonstrated). The network that sees the phases hands over from
            contact early (above), so its teacher holds contact longer.
        rule: The hand-over rule's thresholds (:class:`pbhw.policy.handover_rule.HandoverRuleConfig`).
        geometry_copies: Copies of the teacher's states in the imitation data with the object's
            shape varied (:func:`geometry_augmented`; 0: none).
        geometry_offset_m: Largest offset [m] per axis added to a plane's d entry in a copy.
        geometry_box_px: Largest shift [px] of a plane's box centre in a copy.
        hold_targets: The network sees a lost d^f / d^n held where it was last seen, as the
            skills do (:class:`pbhw.sensing.blending_state.TargetHold`), and in half the imitation
            copies b^f is lost during reach. Without it the network learns from the cap
            that "far plane lost" means "past reach".
        farther_offset_m: In each imitation copy, where the teacher ran adjust, d^n is also moved
            by up to this much [m] per axis, row by row, with the sign that takes it farther from
            where adjust handed over to contact (the mean d^n there): farther off, the label
            (adjust) still right. 0: off. The cap shows d^n only along its own approach.
        phases: The network also sees the primitives' canonical states x_m
            (:class:`pbhw.sensing.blending_state.BlendObservation`): how far each skill has run, the
            blended system's own state, which s_t alone does not carry. Without them the
            network must tell from the object alone which skill is due, which does not
            transfer; with them it keeps its teacher's schedule, contact included, hence
            ``teacher_contact_scale``.
        vary_unread: Vary in the imitation copies what the hand-over rule does not read
            (:func:`geometry_augmented`): f_c in the final skill, reach's phase after reach.
            Without it the network keys on what the cap happens to
            show there (|f_c| small until the final skill) and goes back to reach during the
            dial's final turn.
        closing_window_s: The network also sees how fast |d^n| closed over this window [s]
            (:class:`pbhw.sensing.blending_state.BlendObservation`; 0: not), what the hand-over rule
            ends adjust on (``pbhw train --teacher rule`` sets the rule's window). Without it the
            rule's network hands adjust over on adjust's phase, where the cap's adjust ends,
            not where |d^n| has settled.
    """

    teacher_episodes: int = 16
    episodes: int = 16
    mask: str = "all"
    decision_every: int = 10
    bc_steps: int = 1500
    bc_lr: float = 1e-3
    bc_log_std: float = -3.0
    critic_warmup: int = 1000
    updates_per_step: int = 1
    anchor_steps: int = 1
    teacher: str = "rule"
    teacher_reach_path_fraction: float = 0.6
    teacher_contact_scale: float = 2.0
    rule: HandoverRuleConfig = field(default_factory=HandoverRuleConfig)
    geometry_copies: int = 8
    geometry_offset_m: float = 0.06
    geometry_box_px: float = 40.0
    hold_targets: bool = True
    farther_offset_m: float = 0.12
    phases: bool = True
    vary_unread: bool = True
    closing_window_s: float = HandoverRuleConfig.window_s
    sac: SACConfig = field(
        default_factory=lambda: SACConfig(
            gamma=0.98, batch_size=128, lr_actor=3e-5, init_alpha=0.02, target_entropy=-20.0, buffer_size=50_000
        )
    )

    def __post_init__(self) -> None:
        if self.teacher_episodes < 1 or self.episodes < 0 or self.decision_every < 1:
            raise ConfigError("train.blend-state", "need teacher_episodes >= 1, episodes >= 0, decision_every >= 1")
        if self.geometry_copies < 0 or not (self.geometry_offset_m >= 0 and self.geometry_box_px >= 0):
            raise ConfigError("train.blend-state.geometry", "copies, offset and box range must be >= 0")
        if self.teacher not in TEACHERS:
            raise ConfigError("train.blend-state.teacher", f"must be one of {TEACHERS}, got {self.teacher!r}")
        fraction = self.teacher_reach_path_fraction
        if not 0.0 < fraction <= 1.0:
            raise ConfigError("train.blend-state.teacher_reach_path_fraction", f"must be in (0, 1], got {fraction}")
        if not 0.0 < self.teacher_contact_scale <= 4.0:
            raise ConfigError(
                "train.blend-state.teacher_contact_scale", f"must be in (0, 4], got {self.teacher_contact_scale}"
            )
        if not 0.0 <= self.closing_window_s <= 1.0:
            raise ConfigError(
                "train.blend-state.closing_window_s", f"must be in [0, 1] s, got {self.closing_window_s}"
            )
        AblationMask.parse(self.mask)  # a bad mask names the entry and the valid ones


class _Imitation:
    """Cross-entropy of the actor's deterministic blend to the teacher's ratios on the teacher's
    states (its own Adam over the trunk and the mean head, batches of 256, seeded)."""

    def __init__(self, agent: SAC, states: FloatArray, ratios: FloatArray, lr: float, seed: int) -> None:
        self.actor = agent.actor
        self.obs = torch.as_tensor(states, dtype=torch.float32)
        self.target = torch.as_tensor(ratios, dtype=torch.float32)
        self.gen = torch.Generator().manual_seed(seed)
        self.opt = torch.optim.Adam([*self.actor.trunk.parameters(), *self.actor.mean.parameters()], lr=lr)

    def step(self) -> None:
        idx = torch.randint(0, len(self.obs), (min(256, len(self.obs)),), generator=self.gen)
        logits = self.actor.logit_scale * self.actor.deterministic(self.obs[idx])
        loss = -(self.target[idx] * torch.log_softmax(logits, dim=-1)).sum(-1).mean()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()

    def distance(self) -> float:
        """Mean total-variation distance between the actor's blend and the teacher's."""
        with torch.no_grad():
            return float(0.5 * (self.actor.blend(self.obs) - self.target).abs().sum(-1).mean())


def geometry_augmented(
    states: FloatArray, ratios: FloatArray, cfg: StateBlendConfig, rng: np.random.Generator
) -> tuple[FloatArray, FloatArray]:
    """The teacher's (states, ratios) and ``cfg.geometry_copies`` copies of them as if the
    object were shaped otherwise, each copy with its own draw:

    * where the teacher ran reach (primitive 0), the *near*-plane entries move: d^n by an offset
      (uniform within ``geometry_offset_m`` per axis), b^n's centre by up to
      ``geometry_box_px`` and its size by a factor in [0.5, 1.5];
    * everywhere else the *far*-plane entries move the same way (d^f, b^f), or, in half the
      copies, are lost (invalid, as when the far part leaves the finger camera's view), and
      b^n's size is scaled (b^n's centre and d^n, which end adjust, stay exact);
    * with ``cfg.hold_targets`` (d^f held once seen, :class:`pbhw.sensing.blending_state.TargetHold`),
      in half the copies b^f is also lost where the teacher ran reach: the far part may leave
      the view during reach (the dial's knob does), and only its held d^f then goes on;
    * with ``cfg.farther_offset_m``, where the teacher ran adjust, d^n moves farther from where
      adjust handed over (see :class:`StateBlendConfig`);
    * with ``cfg.vary_unread``, what the hand-over rule does not read changes: where the
      teacher ran the final skill, f_c turns by a random rotation, scales by a factor in
      [1/3, 3] and gains noise of up to 8 N per axis and row; past reach, reach's phase (frozen
      there) drops to a draw in [0.4, 1] where it was higher.

    Columns past the validity flags (the primitives' phases, :attr:`StateBlendConfig.phases`)
    stay exact. The entries that decide a hand-over (d^f ends reach, d^n ends adjust, f_c / p_c end
    contact) so stay exact, but the network cannot key on what one object has and another has
    not: the fixed offset between its far and near parts, the size of its near part, the moment
    its far part leaves the view (the causes of a transferred state blend that never left
    reach, or never left adjust). Invalid (zeroed) entries stay zero."""
    out_s, out_r = [states], [ratios]
    running = np.argmax(ratios, axis=1)
    reach = running == 0

    # d^n where the teacher handed over from adjust (1) to contact (2)
    dns, dn_flag = BlendingState.vector_slice("d_n")
    adjust = running == 1
    handed = np.flatnonzero(adjust[:-1] & (running[1:] == 2)) + 1
    handed = handed[states[handed, dn_flag] > 0]
    handover_n = states[handed, dns].mean(axis=0) if len(handed) else None

    def farther(s: FloatArray) -> None:
        # In adjust, d^n pushed away from its hand-over point: farther off, still adjust.
        if handover_n is None or cfg.farther_offset_m <= 0:
            return
        on = adjust & (s[:, dn_flag] > 0)
        o = rng.uniform(-cfg.farther_offset_m, cfg.farther_offset_m, (int(on.sum()), 3))
        a = s[on, dns] - handover_n
        sign = np.where(((a + o) ** 2).sum(1) >= ((a - o) ** 2).sum(1), 1.0, -1.0)
        s[on, dns] += sign[:, None] * o

    def move(s: FloatArray, rows: Any, box: str, dist: str | None) -> None:
        bs, bflag = BlendingState.vector_slice(box)
        on_b = rows & (s[:, bflag] > 0)
        s[on_b, bs.start + 2 : bs.stop] *= rng.uniform(0.5, 1.5)
        if dist is None:
            return
        ds, dflag = BlendingState.vector_slice(dist)
        s[on_b, bs.start : bs.start + 2] += rng.uniform(-cfg.geometry_box_px, cfg.geometry_box_px, 2)
        s[rows & (s[:, dflag] > 0), ds] += rng.uniform(-cfg.geometry_offset_m, cfg.geometry_offset_m, 3)

    def lose(s: FloatArray, rows: Any, names: tuple[str, ...]) -> None:
        for name in names:
            values, flag = BlendingState.vector_slice(name)
            s[rows, values] = 0.0
            s[rows, flag] = 0.0

    final = running == ratios.shape[1] - 1
    n_entries = BlendingState.size()

    def vary_unread(s: FloatArray) -> None:
        # What the hand-over rule does not read: f_c in the final skill, reach's phase after it.
        fs, f_flag = BlendingState.vector_slice("f_c")
        on = final & (s[:, f_flag] > 0)
        q, r = np.linalg.qr(rng.normal(size=(3, 3)))
        scale = math.exp(rng.uniform(-math.log(3.0), math.log(3.0)))
        s[on, fs] = s[on, fs] @ (q * np.sign(np.diag(r))).T * scale + rng.uniform(-8.0, 8.0, (int(on.sum()), 3))
        if s.shape[1] > n_entries:  # the primitives' phases; reach's is frozen once it is past
            s[~reach, n_entries] = np.minimum(s[~reach, n_entries], rng.uniform(0.4, 1.0))

    for _ in range(cfg.geometry_copies):
        s = states.copy()
        move(s, reach, "b_n", "d_n")
        if cfg.hold_targets and rng.random() < 0.5:
            lose(s, reach, ("b_f",))
        if rng.random() < 0.5:
            move(s, ~reach, "b_f", "d_f")
        else:
            lose(s, ~reach, ("b_f", "d_f"))
        move(s, ~reach, "b_n", None)
        farther(s)
        if cfg.vary_unread:
            vary_unread(s)
        out_s.append(s)
        out_r.append(ratios)
    return np.concatenate(out_s), np.concatenate(out_r)


def _imitate(imitation: _Imitation, cfg: StateBlendConfig) -> float:
    """Fit the actor to the teacher (``cfg.bc_steps``), set its exploration σ; returns the
    final total-variation distance."""
    for _ in range(cfg.bc_steps):
        imitation.step()
    with torch.no_grad():
        torch.nn.init.zeros_(imitation.actor.log_std.weight)
        torch.nn.init.constant_(imitation.actor.log_std.bias, cfg.bc_log_std)
    return imitation.distance()


def _run_sac_episode(
    env: TrialBlendEnv, agent: SAC, choose: Callable[[FloatArray], tuple[FloatArray, FloatArray]]
) -> tuple[EpisodeResult, int, list[FloatArray], list[FloatArray]]:
    """One episode: ``choose(obs) -> (action, ratios)`` each decision; transitions go to the
    buffer. Returns the result, the decisions taken and the (states, ratios) visited."""
    obs = env.reset()
    n = 0
    states, chosen = [], []
    while True:
        action, ratios = choose(obs)
        states.append(obs)
        chosen.append(ratios)
        nxt, reward, done = env.step(ratios)
        agent.buffer.add(obs, action, reward, nxt, done)
        n += 1
        obs = nxt
        if done:
            assert env.last_result is not None
            return env.last_result, n, states, chosen


def train_state_blending(
    task: str,
    dmps: Mapping[str, DMP],
    teacher: BlendingStrategy,
    runner: EpisodeRunner,
    cfg: StateBlendConfig | None = None,
    *,
    seed: int = 0,
    checkpoint: str | Path | None = None,
    resume: bool = False,
    progress: Progress = _no_progress,
) -> TrainedBlend:
    """Imitation of ``teacher`` then SAC on s_t (see the module docstring). Teacher episodes
    are trial indices 0.., SAC's follow; ``checkpoint`` (a torch file) is written after every
    episode and, with ``resume``, continued from."""
    cfg = cfg or StateBlendConfig()
    sac_cfg = SACConfig(**{**asdict(cfg.sac), "seed": seed})
    mask = AblationMask.parse(cfg.mask)
    env = TrialBlendEnv(
        task, dmps, runner, cfg.decision_every, mask=mask, hold_targets=cfg.hold_targets, phases=cfg.phases,
        closing_window_s=cfg.closing_window_s,
    )
    agent = SAC(env.observe.size(), len(dmps), sac_cfg, mask)
    curve = TrainingCurve("blend-state", task)
    teacher_states: list[FloatArray] = []
    teacher_ratios: list[FloatArray] = []
    phase, done_eps, wall_before, bc_tv = "teacher", 0, 0.0, float("nan")
    if resume and checkpoint is not None and Path(checkpoint).exists():
        ck = torch.load(Path(checkpoint), map_location="cpu", weights_only=True)
        if ck.get("kind") != "blend-state" or ck.get("task") != task:
            raise ConfigError("train.resume", f"{checkpoint} is not a blend-state checkpoint for {task!r}")
        agent.load_state_dict(ck["sac"], source=str(checkpoint))
        agent.buffer.load_state_dict(ck["buffer"])
        curve = TrainingCurve.from_json(ck["curve"])
        teacher_states = list(np.asarray(ck["teacher_states"]))
        teacher_ratios = list(np.asarray(ck["teacher_ratios"]))
        phase, done_eps, wall_before, bc_tv = ck["phase"], int(ck["episodes_done"]), float(ck["wall_s"]), ck["bc_tv"]
    wall0 = time.perf_counter()
    total = cfg.teacher_episodes + cfg.episodes
    env.next_index = done_eps

    def save() -> None:
        if checkpoint is None:
            return
        Path(checkpoint).parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(checkpoint).with_suffix(".tmp")
        torch.save(
            {
                "kind": "blend-state", "task": task, "phase": phase, "episodes_done": done_eps,
                "sac": agent.state_dict(), "buffer": agent.buffer.state_dict(), "curve": curve.to_json(),
                "teacher_states": torch.as_tensor(np.asarray(teacher_states).reshape(-1, env.observe.size())),
                "teacher_ratios": torch.as_tensor(np.asarray(teacher_ratios).reshape(-1, len(dmps))),
                "wall_s": wall_before + time.perf_counter() - wall0, "bc_tv": bc_tv,
            },
            tmp,
        )  # fmt: skip
        tmp.replace(checkpoint)

    # A time strategy is asked at each decision and held; any other teacher (it reads s_t)
    # drives the trial at every policy step.
    per_step = not isinstance(teacher, TimeBlendingStrategy)

    def teacher_choice(obs: FloatArray) -> tuple[FloatArray, FloatArray]:
        if per_step:
            assert env.last_taught is not None
            r = np.asarray(env.last_taught, dtype=float)
        else:
            r = teacher.ratios(env.last_t_s)
        return ratios_to_action(r, agent.actor.logit_scale), r

    def agent_choice(obs: FloatArray) -> tuple[FloatArray, FloatArray]:
        a = agent.act(obs)
        return a, agent.ratios(a)

    progress(done_eps, total, None)
    try:
        env.teacher = teacher if per_step else None
        while done_eps < cfg.teacher_episodes:
            result, _, states, ratios = _run_sac_episode(env, agent, teacher_choice)
            teacher_states += states
            teacher_ratios += ratios
            curve.add(0, result)
            done_eps += 1
            save()
            progress(done_eps, total, result)
        imitated = geometry_augmented(
            np.asarray(teacher_states), np.asarray(teacher_ratios), cfg, np.random.default_rng(seed)
        )
        if phase == "teacher":
            st = imitated[0]
            agent.set_normalization(st.mean(axis=0), np.maximum(st.std(axis=0), 1e-2))
            bc_tv = _imitate(_Imitation(agent, *imitated, cfg.bc_lr, seed), cfg)
            for _ in range(cfg.critic_warmup):
                agent.update(update_actor=False)
            phase = "sac"
            save()
        env.teacher = None
        anchor = _Imitation(agent, *imitated, cfg.bc_lr, seed + 1)
        while done_eps < total:
            result, n, _, _ = _run_sac_episode(env, agent, agent_choice)
            for _ in range(n * cfg.updates_per_step):
                agent.update()
                for _ in range(cfg.anchor_steps):
                    anchor.step()
            curve.add(1, result)
            done_eps += 1
            save()
            progress(done_eps, total, result)
    finally:
        env.close()
    strategy = agent.strategy()
    policy = BlendPolicy(
        "blend-state", task, dmps,
        StateBlendingStrategy(strategy.actor, strategy.mask, cfg.hold_targets, cfg.phases, cfg.closing_window_s),
    )  # fmt: skip
    return TrainedBlend(
        policy, curve, done_eps, wall_before + time.perf_counter() - wall0,
        {"imitation_tv": bc_tv, "sac_updates": agent.updates, "alpha": agent.alpha},
    )  # fmt: skip


def evaluate_policy(policy: BlendPolicy, runner: EpisodeRunner, indices: Sequence[int]) -> list[EpisodeResult]:
    """Episodes of ``policy`` (deterministic) at the given trial indices of ``runner``."""
    return [runner.run(policy, i) for i in indices]


def success_rate(results: Sequence[EpisodeResult]) -> float:
    return float(np.mean([r.success for r in results])) if results else math.nan
