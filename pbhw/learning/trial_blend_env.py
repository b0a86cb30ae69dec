"""Trials as SAC episodes for the state-dependent blending strategy (paper eq. 5).

:class:`TrialBlendEnv` is a :class:`pbhw.learning.sac.BlendEnv` whose episodes are trials of the
evaluation's protocol: the trial runs in a worker thread and its policy asks the agent for the
blend ratios every ``decision_every`` policy steps (action repeat, so that γ spans the seconds
of a task), holding them in between; the step reward is the episode return spread over time
(:class:`~pbhw.learning.training_episode.StepReward`). A timeout ends the episode as terminal.
:func:`ratios_to_action` maps ratios to the agent's bounded action space.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from pbhw.errors import ConfigError, PbhwError
from pbhw.evaluation.protocol import TrialInterruptedError
from pbhw.learning.training_episode import EpisodeResult, EpisodeRunner, StepReward
from pbhw.policy.blend_policy import BlendPolicy
from pbhw.policy.blending import BlendingStrategy
from pbhw.policy.dmp import DMP
from pbhw.samples import FloatArray
from pbhw.sensing.blending_state import AblationMask, BlendingState, BlendObservation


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
