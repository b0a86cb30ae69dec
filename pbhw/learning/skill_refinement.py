"""REPS fine-tuning of one skill's DMP weights on that skill's own reward (paper III-E).

After imitation (:mod:`pbhw.learning.skill_fitting`) each skill is refined by episodic REPS
(:class:`pbhw.learning.reps.REPS`, diagonal Gaussian over the DMP's flat weights, mean = the regressed
weights). An episode is one trial of the evaluation's protocol (start in the cube, reset check,
policy, retract; :class:`pbhw.learning.training_episode.EpisodeRunner`) with baseline 1's skill sequence
in which the refined skill uses the sampled weights; the trial is cut short after that skill
(``time_limit_s`` = the durations up to its end) except for the final skill. The skill's reward
is read by a :class:`SkillProbe` from what the policy sees when the skill ends:

* reach / adjust: −‖(y_end − g) − o‖ / 1 cm — the end position relative to the sensed target g
  (far / near plane, held like the DMP holds it) against the demonstrated end offset o (the mean
  of y_end − g over the demonstrations, :func:`demonstrated_offset`);
* contact: −|‖f_c,end‖ − ‖f_g‖| / 1 N − max(0, max ‖f_c‖ − 2 ‖f_g‖) / 1 N — reach the goal
  force without overshoot;
* final skill: the episode's task progress from the reward sensor (the runner's progress in
  [0, 1] plus its success bonus), plus ``press_weight`` × the press made after the first touch
  (‖f_c‖ ≥ half the contact skill's goal force) along the demonstrated press, as a fraction of
  it (:func:`demonstrated_press`), capped at ``press_cap``. The press term gives the search a
  gradient where the reward sensor has none: the breaker reads only off / on, so a final skill
  that starts short of the rocker (the transferred chain's contact ends 5–10 mm above it) and
  pushes too little scores 0 in every episode however close it came.

The press is learnt for the chain it is refined in (a chain that hands over lower and sooner
makes the same press bear into the breaker's rocker stop), so each blend's transfer refines it
once more in that blend's own chain (``chain``, :data:`pbhw.learning.presets.REFINED_IN_CHAIN`).
Measured figures: docs/experiments.md, section "Training the shipped policies: what was tried".

A safety stop or an arm reflex costs ``failure_cost``. The search std is ``rel_std`` × |w| +
``abs_std`` per weight. Checkpoints (JSON, after every episode) resume.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from pbhw.errors import ConfigError
from pbhw.learning.reps import REPS
from pbhw.learning.training_curve import TrainingCurve, read_checkpoint, write_checkpoint
from pbhw.learning.training_episode import EpisodeResult, EpisodeRunner
from pbhw.policy.demonstration import Demonstration
from pbhw.policy.interface import Policy, PolicyAction, PolicyContext
from pbhw.policy.skill_sequence_policy import SkillSequencePolicy
from pbhw.policy.skill_set import SkillSet
from pbhw.samples import FloatArray, RobotState
from pbhw.sensing.blending_state import BlendingState

TARGET_OF = {"reach": "d_f", "adjust": "d_n"}
"""The distance entry whose sensed target a free-space skill's end is scored against."""
FAILURE_CAUSES = ("safety_stop", "reflex", "arm_error")


def demonstrated_offset(demos: Sequence[Demonstration], src: str) -> FloatArray:
    """Mean over demonstrations of y_end − g [m] (3,), g = y + d at the last valid sample."""
    offs = []
    for d in demos:
        ok = np.flatnonzero(d.valid(src))
        if ok.size:
            offs.append(d.y[-1] - (d.y[ok[-1]] + d.features[src][ok[-1]]))
    if not offs:
        raise ConfigError(f"refine.{src}", "no demonstration has a valid sensed target")
    return np.asarray(np.mean(offs, axis=0))


def demonstrated_press(demos: Sequence[Demonstration]) -> FloatArray:
    """Mean over demonstrations of the press [m] (3,): the displacement from the skill's first
    sample (the touch) to its sample farthest from it."""
    if not demos:
        raise ConfigError("refine.demos", "the final skill's press needs its demonstrations")
    presses = []
    for d in demos:
        disp = d.y - d.y[0]
        presses.append(disp[int(np.argmax(np.linalg.norm(disp, axis=1)))])
    return np.asarray(np.mean(presses, axis=0))


class SkillProbe:
    """Records, for one skill of a :class:`SkillSequencePolicy`, what the policy sees while it
    runs: the end-effector position, the held sensed target (y + d, last valid), the contact
    force; :meth:`reward` scores the skill's end (module docstring)."""

    def __init__(
        self,
        skill: str,
        goal_force_N: float = 0.0,
        offset_m: FloatArray | None = None,
        press_m: FloatArray | None = None,
        touch_force_N: float = 0.0,
        press_cap: float = 1.0,
    ) -> None:
        self.skill = skill
        self.goal_force_N = float(goal_force_N)
        self.offset_m = None if offset_m is None else np.asarray(offset_m, dtype=float)
        self.press_m = None if press_m is None else np.asarray(press_m, dtype=float)
        self.touch_force_N = float(touch_force_N)
        self.press_cap = float(press_cap)
        self.touch_m: FloatArray | None = None
        self.pressed = 0.0
        self.y_end: FloatArray | None = None
        self.target_m: FloatArray | None = None
        self.f_end_N = 0.0
        self.f_max_N = 0.0

    def observe(self, active: str | None, p_m: FloatArray, s_t: BlendingState) -> None:
        if active != self.skill:
            return
        self.y_end = np.array(p_m, dtype=float)
        src = TARGET_OF.get(self.skill)
        if src is not None and s_t[src].valid:
            self.target_m = p_m + s_t[src].value
        f = s_t["f_c"]
        if f.valid:
            self.f_end_N = float(np.linalg.norm(f.value))
            self.f_max_N = max(self.f_max_N, self.f_end_N)
            if self.touch_m is None and self.press_m is not None and self.f_end_N >= self.touch_force_N:
                self.touch_m = self.y_end.copy()
        if self.touch_m is not None and self.press_m is not None:
            along = float(np.dot(self.y_end - self.touch_m, self.press_m)) / float(np.dot(self.press_m, self.press_m))
            self.pressed = max(self.pressed, min(along, self.press_cap))

    def reward(self) -> float:
        """The skill's reward (higher is better); −10 if the skill never ran or never saw its
        target. The final skill's is the episode return plus :attr:`pressed` (the caller's)."""
        if self.y_end is None:
            return -10.0
        if self.skill in TARGET_OF:
            if self.target_m is None or self.offset_m is None:
                return -10.0
            return -float(np.linalg.norm(self.y_end - self.target_m - self.offset_m)) / 0.01
        over = max(0.0, self.f_max_N - 2.0 * self.goal_force_N)
        return -abs(self.f_end_N - self.goal_force_N) - over


class _Probed:
    """A policy over the skill set (baseline 1's sequence, a transferred blend) that feeds a
    :class:`SkillProbe` every step; the active skill is the one with the largest ratio (the
    sequence's ratios are one-hot on its running skill)."""

    def __init__(self, policy: Policy, probe: SkillProbe) -> None:
        self.policy = policy
        self.probe = probe

    @property
    def name(self) -> str:
        return self.policy.name

    @property
    def primitives(self) -> tuple[str, ...]:
        return self.policy.primitives

    def check_artifact(self, task: str) -> None:
        self.policy.check_artifact(task)

    def reset(self, context: PolicyContext) -> None:
        self.policy.reset(context)

    def act(self, state: RobotState, s_t: BlendingState) -> PolicyAction:
        out = self.policy.act(state, s_t)
        active = max(out.ratios, key=lambda k: out.ratios[k]) if out.ratios else None
        self.probe.observe(active, np.asarray(state.O_T_EE[:3, 3], dtype=float), s_t)
        return out


KEEP = ("last", "best")
"""The values of :attr:`RefineConfig.keep`."""


@dataclass(frozen=True)
class RefineConfig:
    """Budget and search of one skill's refinement.

    Attributes:
        iterations, samples: REPS updates and episodes per update.
        epsilon: KL bound [nats].
        rel_std: Search std per weight, × |w|, plus ``abs_std``.
        abs_std: Search std floor per weight (weights are in metres of end offset per unit
            feature, e.g. the constant feature's ψ_0 weight is the rest point's offset) [m].
        failure_cost: Subtracted after a safety stop or reflex.
        margin_s: Extra policy time after a non-final skill ends [s].
        press_weight: Weight of the final skill's press term (module docstring) [-].
        press_cap: Its cap, in demonstrated presses [-].
        keep: Which weights the skill ends with: ``"last"`` (every shipped artifact), the
            search mean after the last update; or ``"best"``, the search mean whose batch had
            the highest mean return. Once a batch succeeds throughout, the press term still
            pays for pressing deeper, and the search can follow it past the point where presses
            start to fail; "best" keeps a mean whose batch succeeded (figures:
            docs/experiments.md).
    """

    iterations: int = 3
    samples: int = 8
    epsilon: float = 0.5
    rel_std: float = 0.1
    abs_std: float = 0.005
    failure_cost: float = 5.0
    margin_s: float = 0.05
    press_weight: float = 0.5
    press_cap: float = 1.5
    keep: str = "last"

    def __post_init__(self) -> None:
        if self.iterations < 1 or self.samples < 2 or self.rel_std < 0 or not self.abs_std > 0:
            raise ConfigError(
                "refine", f"need iterations >= 1, samples >= 2, rel_std >= 0, abs_std > 0; got {asdict(self)}"
            )
        if self.keep not in KEEP:
            raise ConfigError("refine.keep", f"must be one of {KEEP}, got {self.keep!r}")


@dataclass
class Refinement:
    """Outcome of one skill's refinement: the curve, returns per iteration, KL per update."""

    skill: str
    curve: TrainingCurve
    mean_returns: list[float] = field(default_factory=list)
    kl: list[float] = field(default_factory=list)
    wall_s: float = 0.0
    kept_iteration: int = -1
    """The iteration whose search mean the skill ends with (``keep``; the last update's mean is
    iteration ``len(mean_returns)``)."""


@dataclass
class _Search:
    """Where one skill's REPS search is, resumable: the search, the current batch and its
    returns, the best search mean so far (for ``keep="best"``) and the outcome so far; a JSON
    checkpoint after every episode (:meth:`save`), continued from by :meth:`resume`."""

    kind: str
    task: str
    cfg: RefineConfig
    reps: REPS
    out: Refinement
    checkpoint: str | Path | None
    best: dict[str, Any]
    batch: list[list[float]] = field(default_factory=list)
    returns: list[float] = field(default_factory=list)
    wall_before: float = 0.0
    wall0: float = field(default_factory=time.perf_counter)
    """``time.perf_counter()`` when this session's search started [s]."""

    def resume(self) -> None:
        """Continue from the checkpoint (search, curve, batch, returns, KL, mean returns, best)."""
        assert self.checkpoint is not None
        doc = read_checkpoint(self.checkpoint, self.kind, self.task)
        self.reps = REPS.from_state_dict(doc["reps"])
        self.out.curve = TrainingCurve.from_json(doc["curve"])
        self.batch, self.returns, self.out.kl, self.out.mean_returns = (
            doc["batch"], doc["returns"], doc["kl"], doc["mean_returns"],
        )  # fmt: skip
        self.wall_before = float(doc["wall_s"])
        self.best = doc.get("best", self.best)

    def wall_s(self) -> float:
        """Search wall time so far, earlier sessions included [s]."""
        return self.wall_before + time.perf_counter() - self.wall0

    def save(self) -> None:
        """Write the JSON checkpoint (nothing without one)."""
        if self.checkpoint is not None:
            out = self.out
            write_checkpoint(
                self.checkpoint,
                {
                    "kind": self.kind, "task": self.task, "config": asdict(self.cfg), "reps": self.reps.state_dict(),
                    "curve": out.curve.to_json(), "batch": self.batch, "returns": self.returns, "kl": out.kl,
                    "mean_returns": out.mean_returns, "best": self.best,
                    "wall_s": self.wall_s(),
                },
            )  # fmt: skip

    def run(
        self,
        runner: EpisodeRunner,
        sample: Callable[[Sequence[float]], _Probed],
        final: bool,
        progress: Callable[[int, int, EpisodeResult | None], None] | None,
    ) -> None:
        """The search's remaining iterations: episode ``i·samples + j`` (iteration i, sample j)
        is trial ``i·samples + j`` of ``runner``, its policy ``sample(w)``; each scored by
        :func:`_episode_return` (the ``final`` skill's or another's), checkpointed, reported."""
        cfg, out = self.cfg, self.out
        total = cfg.iterations * cfg.samples
        while self.reps.iteration < cfg.iterations:
            if not self.batch:
                self.batch = self.reps.ask(cfg.samples).tolist()
                self.returns = []
            first = self.reps.iteration * cfg.samples
            todo = [(first + j, self.batch[j]) for j in range(len(self.returns), cfg.samples)]
            for result, ran in runner.run_batch(todo, sample):
                probe = ran.probe  # type: ignore[attr-defined]
                self.returns.append(_episode_return(result, probe, final, cfg))
                out.curve.add(self.reps.iteration, replace(result, ret=self.returns[-1]))
                self.save()
                if progress is not None:
                    progress(len(out.curve.rows), total, result)
            self.tell()

    def tell(self) -> None:
        """End of an iteration: update the search on the batch's returns, note the best mean
        (the mean the batch was drawn from), start a new batch, checkpoint."""
        searched = {"iteration": self.reps.iteration, "mean": self.reps.mean.tolist()}
        upd = self.reps.tell(np.asarray(self.batch), np.asarray(self.returns))
        self.out.kl.append(upd.kl)
        self.out.mean_returns.append(upd.mean_return)
        if upd.mean_return > self.best["mean_return"]:
            self.best = {**searched, "mean_return": upd.mean_return}
        self.batch, self.returns = [], []
        self.save()


def _check_refinable(skills: SkillSet, skill: str, chain: Callable[[SkillSet], Policy] | None) -> None:
    """Raise :class:`ConfigError` unless ``skill`` is one of the set's (and, with a ``chain``, its final one)."""
    order = skills.skills
    if skill not in order:
        raise ConfigError("refine.skill", f"{skill!r} is not a skill of {skills.task}: {list(order)}")
    if chain is not None and skill != order[-1]:
        raise ConfigError(
            "refine.chain", f"only the final skill ({order[-1]}) is refined in another chain, not {skill}"
        )


def _probe_maker(
    skills: SkillSet, skill: str, demos: Sequence[Demonstration], press_cap: float
) -> Callable[[], SkillProbe]:
    """A fresh :class:`SkillProbe` per episode for ``skill``: the demonstrated end offset (reach /
    adjust), the goal force |f_g| [N], the demonstrated press (final skill) and the touch force,
    half the contact skill's goal force [N] (1 N without one)."""
    order = skills.skills
    dmp = skills.dmps[skill]
    offset = demonstrated_offset(demos, TARGET_OF[skill]) if skill in TARGET_OF else None
    goal_force = float(np.linalg.norm(dmp.goals["f_c"])) if "f_c" in dmp.goals else 0.0
    press = demonstrated_press(demos) if skill == order[-1] else None
    contact_goals = skills.dmps[order[-2]].goals
    touch_force = 0.5 * float(np.linalg.norm(contact_goals["f_c"])) if "f_c" in contact_goals else 1.0
    return functools.partial(SkillProbe, skill, goal_force, offset, press, touch_force, press_cap)


def _episode_return(result: EpisodeResult, probe: SkillProbe, final: bool, cfg: RefineConfig) -> float:
    """What the search maximises for one episode: the final skill's episode return plus its press
    term, another skill's :meth:`SkillProbe.reward`; less ``failure_cost`` after a failure
    (:data:`FAILURE_CAUSES`); −1000 where not finite."""
    r = result.ret + cfg.press_weight * probe.pressed if final else probe.reward()
    if result.cause in FAILURE_CAUSES:
        r -= cfg.failure_cost
    return float(r) if math.isfinite(r) else -1e3


def refine_skill(
    skills: SkillSet,
    skill: str,
    runner: EpisodeRunner,
    cfg: RefineConfig | None = None,
    *,
    demos: Sequence[Demonstration] = (),
    seed: int = 0,
    checkpoint: str | Path | None = None,
    resume: bool = False,
    progress: Callable[[int, int, EpisodeResult | None], None] | None = None,
    chain: Callable[[SkillSet], Policy] | None = None,
) -> Refinement:
    """Refine ``skills.dmps[skill]`` in place with REPS on its own reward (module docstring).

    Args:
        skills: The task's skill set (its other skills run as they are).
        skill: Which skill.
        runner: Training episodes (its protocol's time limit is cut for non-final skills).
        cfg: Budget.
        demos: The skill's demonstrations (reach / adjust: their end offset from the target).
        seed: REPS seed; episode i of the refinement is trial i of the runner.
        checkpoint, resume: JSON checkpoint after every episode; continue from it.
        progress: Called with (episodes done, total, last result).
        chain: The final skill only: the policy its episodes run, built from the skill set with
            the sampled weights (default: baseline 1's sequence). The press is learnt for the
            chain that hands over to it (:data:`pbhw.learning.presets.REFINED_IN_CHAIN`).
    """
    cfg = cfg or RefineConfig()
    order = skills.skills
    _check_refinable(skills, skill, chain)
    dmp = skills.dmps[skill]
    final = skill == order[-1]
    k = order.index(skill)
    switch = {n: skills.durations_s[n] for n in order[:-1]}
    limit = runner.protocol.time_limit_s if final else sum(switch[n] for n in order[: k + 1]) + cfg.margin_s
    run = replace(runner, protocol=replace(runner.protocol, time_limit_s=limit))
    new_probe = _probe_maker(skills, skill, demos, cfg.press_cap)
    w0 = dmp.get_params()
    std = cfg.rel_std * np.abs(w0) + cfg.abs_std
    reps = REPS(w0, std, cfg.epsilon, min_std=1e-3 * std, seed=seed)
    best: dict[str, Any] = {"iteration": -1, "mean_return": -math.inf, "mean": list(w0)}
    out = Refinement(skill, TrainingCurve(f"refine-{skill}", skills.task))
    search = _Search(f"refine-{skill}", skills.task, cfg, reps, out, checkpoint, best)
    if resume and checkpoint is not None and Path(checkpoint).exists():
        search.resume()

    def sample(w: Sequence[float]) -> _Probed:
        dmp.set_params(np.asarray(w))
        probe = new_probe()
        inner = SkillSequencePolicy("baseline1", skills, switch) if chain is None else chain(skills)
        return _Probed(inner, probe)

    search.run(run, sample, final, progress)
    if cfg.keep == "best":
        dmp.set_params(np.asarray(search.best["mean"]))
        out.kept_iteration = int(search.best["iteration"])
    else:
        dmp.set_params(search.reps.mean)
        out.kept_iteration = search.reps.iteration
    out.wall_s = search.wall_s()
    return out


def refine_skills(
    skills: SkillSet,
    names: Sequence[str],
    *,
    demos: Mapping[str, Sequence[Demonstration]],
    cfg: RefineConfig,
    seed: int = 0,
    checkpoint_dir: str | Path | None = None,
    resume: bool = True,
    progress: Callable[[str], Callable[[int, int, EpisodeResult | None], None]] | None = None,
    workers: int = 1,
) -> dict[str, Any]:
    """Refine each of ``names`` in order (each after the previous ones are refined), a batch's
    episodes in ``workers`` processes; returns per skill the mean return per iteration, KL per
    update and wall time (for provenance)."""
    runner = EpisodeRunner(skills.task, seed=seed, workers=workers)
    metrics: dict[str, Any] = {}
    for i, name in enumerate(names):
        ck = None if checkpoint_dir is None else Path(checkpoint_dir) / f"refine_{skills.task}_{name}.json"
        res = refine_skill(
            skills, name, runner, cfg, demos=demos.get(name, ()), seed=seed + 101 * i, checkpoint=ck,
            resume=resume, progress=None if progress is None else progress(name),
        )  # fmt: skip
        metrics[name] = {"mean_return_per_iteration": res.mean_returns, "kl_per_update": res.kl, "wall_s": res.wall_s}
    return metrics
