"""The state-dependent blending strategy's training (paper eq. 5): SAC on s_t through
:class:`pbhw.learning.trial_blend_env.TrialBlendEnv`.

The agent's actor is first fitted by cross-entropy to a teacher's ratios (a time strategy at
the demonstrated schedule, or the hand-over rule :class:`pbhw.policy.handover_rule.HandoverRule`,
which then drives the teacher's trials), the critics are warmed up on those transitions with
the actor held, then SAC runs on its own episodes, each update followed by an imitation step on
the teacher's data (a behaviour-cloning anchor). The imitation data are the teacher's states
and copies of them with the object's geometry varied plane by plane
(:func:`pbhw.learning.state_blend_imitation.geometry_augmented`), so that what the network
learns on the cap is the hand-overs, not the cap's shape. Checkpointed after every episode (a
``weights_only`` torch file), resumed bit for bit. How and why: docs/training.md and
docs/experiments.md.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from pbhw.errors import ConfigError
from pbhw.learning.blend_training import Progress, TrainedBlend, no_progress
from pbhw.learning.sac import SAC, SACConfig
from pbhw.learning.state_blend_imitation import Imitation, geometry_augmented, warm_start
from pbhw.learning.training_curve import TrainingCurve
from pbhw.learning.training_episode import EpisodeResult, EpisodeRunner
from pbhw.learning.trial_blend_env import TrialBlendEnv, ratios_to_action
from pbhw.policy.blend_policy import BlendPolicy
from pbhw.policy.blending import BlendingStrategy
from pbhw.policy.dmp import DMP
from pbhw.policy.handover_rule import HandoverRuleConfig
from pbhw.policy.state_blending import StateBlendingStrategy
from pbhw.policy.time_blending import TimeBlendingStrategy
from pbhw.samples import FloatArray
from pbhw.sensing.blending_state import AblationMask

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
            :data:`pbhw.policy.skill_spec.TURN_BREAKER`).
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
            shape varied (:func:`pbhw.learning.state_blend_imitation.geometry_augmented`; 0: none).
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
            (:func:`pbhw.learning.state_blend_imitation.geometry_augmented`): f_c in the final
            skill, reach's phase after reach. Without it the network keys on what the cap
            happens to show there (|f_c| small until the final skill) and goes back to reach
            during the dial's final turn.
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


Choice = Callable[[FloatArray], tuple[FloatArray, FloatArray]]
"""One decision of an episode: ``choose(obs) -> (action, ratios)``."""


def _run_sac_episode(
    env: TrialBlendEnv, agent: SAC, choose: Choice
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


@dataclass
class _StateBlendRun:
    """Where a state-blend training is, resumable: the teacher's (states, ratios), the phase
    (``"teacher"`` until imitation and the critics' warm-up are done, then ``"sac"``), the
    episodes done and the curve; written as a ``weights_only`` torch checkpoint with the agent and
    its replay buffer after every episode (:meth:`save`), read back by :meth:`resume`."""

    task: str
    agent: SAC
    observe_size: int
    n_primitives: int
    checkpoint: str | Path | None
    curve: TrainingCurve
    teacher_states: list[FloatArray] = field(default_factory=list)
    teacher_ratios: list[FloatArray] = field(default_factory=list)
    phase: str = "teacher"
    done_eps: int = 0
    wall_before: float = 0.0
    bc_tv: float = float("nan")
    wall0: float = 0.0
    """``time.perf_counter()`` when this session's training started [s]."""

    def resume(self) -> None:
        """Continue from the checkpoint (agent, buffer, curve, teacher data, phase, counts)."""
        assert self.checkpoint is not None
        checkpoint, task, agent = self.checkpoint, self.task, self.agent
        ck = torch.load(Path(checkpoint), map_location="cpu", weights_only=True)
        if ck.get("kind") != "blend-state" or ck.get("task") != task:
            raise ConfigError("train.resume", f"{checkpoint} is not a blend-state checkpoint for {task!r}")
        agent.load_state_dict(ck["sac"], source=str(checkpoint))
        agent.buffer.load_state_dict(ck["buffer"])
        self.curve = TrainingCurve.from_json(ck["curve"])
        self.teacher_states = list(np.asarray(ck["teacher_states"]))
        self.teacher_ratios = list(np.asarray(ck["teacher_ratios"]))
        self.phase, self.done_eps, self.wall_before, self.bc_tv = (
            ck["phase"], int(ck["episodes_done"]), float(ck["wall_s"]), ck["bc_tv"],
        )  # fmt: skip

    def wall_s(self) -> float:
        """Training wall time so far, earlier sessions included [s]."""
        return self.wall_before + time.perf_counter() - self.wall0

    def save(self) -> None:
        """Write the checkpoint (atomically: a temporary file renamed); nothing without one."""
        if self.checkpoint is None:
            return
        checkpoint, agent = self.checkpoint, self.agent
        Path(checkpoint).parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(checkpoint).with_suffix(".tmp")
        torch.save(
            {
                "kind": "blend-state", "task": self.task, "phase": self.phase, "episodes_done": self.done_eps,
                "sac": agent.state_dict(), "buffer": agent.buffer.state_dict(), "curve": self.curve.to_json(),
                "teacher_states": torch.as_tensor(np.asarray(self.teacher_states).reshape(-1, self.observe_size)),
                "teacher_ratios": torch.as_tensor(np.asarray(self.teacher_ratios).reshape(-1, self.n_primitives)),
                "wall_s": self.wall_s(), "bc_tv": self.bc_tv,
            },
            tmp,
        )  # fmt: skip
        tmp.replace(checkpoint)

    def finish_episode(self, group: int, result: EpisodeResult, progress: Progress, total: int) -> None:
        """Count an episode of curve group ``group`` (0: teacher, 1: SAC), checkpoint, report."""
        self.curve.add(group, result)
        self.done_eps += 1
        self.save()
        progress(self.done_eps, total, result)


def _teacher_choice(teacher: BlendingStrategy, per_step: bool, env: TrialBlendEnv, agent: SAC) -> Choice:
    """The teacher's decisions: with ``per_step`` the ratios the teacher drove the last policy
    step with (it drives the trial at every step), else the time strategy's ratios at the
    decision's time (held until the next)."""

    def teacher_choice(obs: FloatArray) -> tuple[FloatArray, FloatArray]:
        if per_step:
            assert env.last_taught is not None
            r = np.asarray(env.last_taught, dtype=float)
        else:
            r = teacher.ratios(env.last_t_s)
        return ratios_to_action(r, agent.actor.logit_scale), r

    return teacher_choice


def _sac_episodes(
    run: _StateBlendRun,
    env: TrialBlendEnv,
    anchor: Imitation,
    cfg: StateBlendConfig,
    progress: Progress,
    total: int,
) -> None:
    """SAC's own episodes until ``total`` are done, each followed by ``cfg.updates_per_step``
    updates per decision, each update by ``cfg.anchor_steps`` imitation steps of ``anchor``."""
    agent = run.agent

    def agent_choice(obs: FloatArray) -> tuple[FloatArray, FloatArray]:
        a = agent.act(obs)
        return a, agent.ratios(a)

    while run.done_eps < total:
        result, n, _, _ = _run_sac_episode(env, agent, agent_choice)
        for _ in range(n * cfg.updates_per_step):
            agent.update()
            for _ in range(cfg.anchor_steps):
                anchor.step()
        run.finish_episode(1, result, progress, total)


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
    progress: Progress = no_progress,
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
    run = _StateBlendRun(task, agent, env.observe.size(), len(dmps), checkpoint, TrainingCurve("blend-state", task))
    if resume and checkpoint is not None and Path(checkpoint).exists():
        run.resume()
    run.wall0 = time.perf_counter()
    total = cfg.teacher_episodes + cfg.episodes
    env.next_index = run.done_eps
    # A time strategy is asked at each decision and held; any other teacher (it reads s_t)
    # drives the trial at every policy step.
    per_step = not isinstance(teacher, TimeBlendingStrategy)
    teacher_choice = _teacher_choice(teacher, per_step, env, agent)
    progress(run.done_eps, total, None)
    try:
        env.teacher = teacher if per_step else None
        while run.done_eps < cfg.teacher_episodes:
            result, _, states, ratios = _run_sac_episode(env, agent, teacher_choice)
            run.teacher_states += states
            run.teacher_ratios += ratios
            run.finish_episode(0, result, progress, total)
        imitated = geometry_augmented(
            np.asarray(run.teacher_states), np.asarray(run.teacher_ratios), cfg, np.random.default_rng(seed)
        )
        if run.phase == "teacher":
            run.bc_tv = warm_start(agent, imitated, cfg, seed)
            run.phase = "sac"
            run.save()
        env.teacher = None
        _sac_episodes(run, env, Imitation(agent, *imitated, cfg.bc_lr, seed + 1), cfg, progress, total)
    finally:
        env.close()
    strategy = agent.strategy()
    policy = BlendPolicy(
        "blend-state", task, dmps,
        StateBlendingStrategy(strategy.actor, strategy.mask, cfg.hold_targets, cfg.phases, cfg.closing_window_s),
    )  # fmt: skip
    return TrainedBlend(
        policy, run.curve, run.done_eps, run.wall_s(),
        {"imitation_tv": run.bc_tv, "sac_updates": agent.updates, "alpha": agent.alpha},
    )  # fmt: skip
