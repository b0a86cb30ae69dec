"""The state-dependent blending strategy's training (paper eq. 5): SAC on s_t through
:class:`pbhw.learning.trial_blend_env.TrialBlendEnv`.

The agent's actor is first fitted by cross-entropy to a teacher's ratios (a time strategy at
the demonstrated schedule, or the hand-over rule :class:`pbhw.policy.handover_rule.HandoverRule`,
which then drives the teacher's trials), the critics are warmed up on those transitions with
the actor held, then SAC runs on its own episodes, each update followed by an imitation step on
the teacher's data (a behaviour-cloning anchor). The imitation data are the teacher's states
and copies of them with the object's geometry varied plane by plane
(:func:`geometry_augmented`), so that what the network learns on the cap is the hand-overs, not
the cap's shape. Checkpointed after every episode (a ``weights_only`` torch file), resumed bit
for bit. How and why: docs/training.md and docs/experiments.md.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pbhw.errors import ConfigError
from pbhw.learning.blend_training import Progress, TrainedBlend, no_progress
from pbhw.learning.sac import SAC, SACConfig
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
from pbhw.sensing.blending_state import AblationMask, BlendingState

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
