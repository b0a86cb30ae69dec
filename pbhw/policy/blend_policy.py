"""The trained blended policies the evaluation drives: ``blend-time`` and ``blend-state``
(paper section III-D), as :class:`pbhw.policy.interface.Policy` objects, and their artifacts.

A :class:`BlendPolicy` holds the task's skill DMPs (reach, adjust, contact, final skill; each a
:class:`pbhw.policy.dmp.DMP` adapted by :class:`pbhw.policy.blending.DMPPrimitive`) and a blending strategy
(:class:`~pbhw.policy.time_blending.TimeBlendingStrategy` or
:class:`~pbhw.policy.state_blending.StateBlendingStrategy`)
inside a :class:`~pbhw.policy.blending.BlendedPolicy` (eq. 3 with the eq. 6–7 updates). Each policy
step it takes the end-effector position y from ``O_T_EE`` and its velocity ẏ as the backward
difference of y over the policy step (the runner calls :meth:`BlendPolicy.act` at a fixed
period; on the first step ẏ = 0), the time t since the first step, and s_t as the runner gives
it (already masked by the ablation), and returns a_t = Σ_m β_m ÿ_m with the ratios β by skill
name for the logs.

Artifacts (``<policies>/<method>/<task>.pt`` + ``.json``, :mod:`pbhw.policy.interface`). The ``.pt`` file is
a plain dict of tensors, numbers and strings, read with ``torch.load(..., weights_only=True)``
only::

    {"format": "pbhw.blend-policy/1", "method", "task", "skills": [names in blend order],
     "dmps": {name: DMP.state_dict()}, "strategy": strategy.state_dict()}

The ``.json`` metadata file has ``{"format": "pbhw-policy", "method", "task"}`` plus the
provenance ``pbhw train`` writes (command, seed, git commit, final metrics, wall time).
:func:`write_artifact` writes both durably (temporary name, fsync, rename).
The loaders for both methods are registered with :func:`pbhw.policy.interface.register_loader` when this
module is imported (:func:`pbhw.policy.interface.load_policy` imports it).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pbhw.durable_file import write_durably
from pbhw.policy.blending import BlendedPolicy, BlendingStrategy, DMPPrimitive
from pbhw.policy.dmp import DMP
from pbhw.policy.interface import (
    ARTIFACT_FORMAT,
    PolicyAction,
    PolicyArtifactError,
    PolicyContext,
    check_artifact_metadata,
    register_loader,
)
from pbhw.policy.state_blending import BlendActor, StateBlendingStrategy
from pbhw.policy.time_blending import TimeBlendingStrategy
from pbhw.samples import FloatArray, RobotState
from pbhw.sensing.blending_state import AblationMask, BlendingState

__all__ = [
    "BLEND_METHODS",
    "POLICY_FORMAT",
    "BlendPolicy",
    "EndEffectorVelocity",
    "load_blend_policy",
    "read_policy_file",
    "write_artifact",
]

POLICY_FORMAT = "pbhw.blend-policy/1"
BLEND_METHODS = ("blend-time", "blend-state")


# --------------------------------------------------------------------------- the policy


class EndEffectorVelocity:
    """ẏ [m/s] (3,) as the backward difference of the end-effector position between policy
    steps (robot time); zero on the first step or when the time does not advance."""

    def __init__(self) -> None:
        self._last: tuple[float, FloatArray] | None = None

    def reset(self) -> None:
        self._last = None

    def update(self, t_s: float, y_m: FloatArray) -> FloatArray:
        y = np.asarray(y_m, dtype=float)
        v = np.zeros(3)
        if self._last is not None and t_s > self._last[0]:
            v = (y - self._last[1]) / (t_s - self._last[0])
        self._last = (t_s, y.copy())
        return v


class BlendPolicy:
    """A blended policy (eq. 3, 6–7) over the task's skill DMPs (see the module docstring).

    Args:
        method: ``"blend-time"`` or ``"blend-state"`` (what :attr:`name` reports).
        task: The task the skills were trained for.
        dmps: Skill name → DMP, in blend order (the strategy's primitive order).
        strategy: π^b over ``len(dmps)`` primitives.
    """

    def __init__(self, method: str, task: str, dmps: Mapping[str, DMP], strategy: BlendingStrategy) -> None:
        if len(dmps) != strategy.n_primitives:
            raise PolicyArtifactError(
                f"{method} on {task}: {len(dmps)} skills {list(dmps)}, but the strategy blends {strategy.n_primitives}"
            )
        self.method = method
        self.task = task
        self.dmps = dict(dmps)
        self.strategy = strategy
        self.blended = BlendedPolicy([DMPPrimitive(d) for d in self.dmps.values()], strategy)
        self.velocity = EndEffectorVelocity()
        self.period_s = 0.01
        self._t0: float | None = None
        self.last_ratios: FloatArray = np.zeros(len(self.dmps))

    @property
    def name(self) -> str:
        return self.method

    @property
    def primitives(self) -> tuple[str, ...]:
        return tuple(self.dmps)

    def check_artifact(self, task: str) -> None:
        if task != self.task:
            raise PolicyArtifactError(
                f"{self.method} policy was trained for task {self.task!r}, not {task!r}; "
                f"use the {task} artifact (`pbhw train --method {self.method} --task {task}`)"
            )

    def reset(self, context: PolicyContext) -> None:
        self.check_artifact(context.task)
        self.period_s = float(context.period_s)
        self.velocity.reset()
        self._t0 = None

    def ratios(self, t_s: float, s_t: BlendingState) -> FloatArray:
        """The strategy's blend ratios (M,) at time ``t_s`` [s] since the first step."""
        return self.strategy.ratios(t_s, s_t)

    def act(self, state: RobotState, s_t: BlendingState) -> PolicyAction:
        y = np.asarray(state.O_T_EE[:3, 3], dtype=float)
        if self._t0 is None:  # first step of the trial: every skill starts here with phase 1
            self._t0 = float(state.time)
            for dmp in self.dmps.values():
                dmp.reset(y)
            self.blended.reset(y)
        yd = self.velocity.update(float(state.time), y)
        step = self.blended.step(float(state.time) - self._t0, y, yd, s_t, self.period_s)
        self.last_ratios = step.ratios
        return PolicyAction(step.acceleration, {k: float(r) for k, r in zip(self.dmps, step.ratios, strict=True)})

    # artifacts ------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """The ``.pt`` payload (see the module docstring)."""
        strategy = self.strategy
        if not isinstance(strategy, TimeBlendingStrategy | StateBlendingStrategy):
            raise PolicyArtifactError(f"cannot save a {type(strategy).__name__} strategy")
        return {
            "format": POLICY_FORMAT,
            "method": self.method,
            "task": self.task,
            "skills": list(self.dmps),
            "dmps": {k: d.state_dict() for k, d in self.dmps.items()},
            "strategy": strategy.state_dict(),
        }


def read_policy_file(path: str | Path, fmt: str = POLICY_FORMAT) -> dict[str, Any]:
    """A policy ``.pt`` file read with ``weights_only=True``; its format must be ``fmt``."""
    try:
        payload = torch.load(Path(path), map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as exc:  # refused by the safe unpickler, or corrupt
        raise PolicyArtifactError(f"{path}: not a readable policy artifact ({exc})") from exc
    if not isinstance(payload, dict) or payload.get("format") != fmt:
        got = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise PolicyArtifactError(f"{path}: artifact format {got!r}, expected {fmt!r}")
    return payload


def load_blend_policy(path: Path, meta: Mapping[str, object]) -> BlendPolicy:
    """The loader of ``blend-time`` / ``blend-state`` artifacts (registered with pbhw.policy.interface)."""
    payload = read_policy_file(path)
    method, task = str(meta.get("method")), str(meta.get("task"))
    check_artifact_metadata(dict(payload), method, task, path)  # the .pt agrees with its .json
    dmps = {name: DMP.from_state_dict(payload["dmps"][name], f"{path}.dmps.{name}") for name in payload["skills"]}
    ckpt = payload["strategy"]
    strategy: BlendingStrategy
    if method == "blend-time":
        strategy = TimeBlendingStrategy(
            int(ckpt["n_primitives"]), int(ckpt["n_bases"]), float(ckpt["duration_s"]), float(ckpt["width_s"])
        )
        strategy.load_state_dict(ckpt, source=str(path))
    elif method == "blend-state":
        actor = BlendActor(
            int(ckpt["state_dim"]), int(ckpt["n_primitives"]), int(ckpt["hidden"]), float(ckpt["logit_scale"])
        )
        # Artifacts from before the target hold have no key: their networks saw the losses.
        # Nor those from before the phases: their networks saw the sensors alone.
        # Nor those from before the closing speed: their networks did not see it.
        hold, phases = bool(ckpt.get("hold_targets", False)), bool(ckpt.get("phases", False))
        closing = float(ckpt.get("closing_window_s", 0.0))
        strategy = StateBlendingStrategy(actor, AblationMask.parse(str(ckpt["mask"])), hold, phases, closing)
        strategy.load_state_dict(ckpt, source=str(path))
    else:
        raise PolicyArtifactError(f"{path}: method {method!r} is not a blending method {list(BLEND_METHODS)}")
    return BlendPolicy(method, task, dmps, strategy)


# --------------------------------------------------------------------------- writing artifacts


def write_artifact(
    policies_dir: str | Path, method: str, task: str, payload: Mapping[str, Any], provenance: Mapping[str, Any]
) -> tuple[Path, Path]:
    """Write ``<policies_dir>/<method>/<task>.pt`` (``payload``, via torch.save) and its ``.json``
    metadata (format, method, task and ``provenance``) durably; returns both paths."""
    from pbhw.policy.interface import artifact_paths

    if payload.get("method") != method or payload.get("task") != task:
        raise PolicyArtifactError(
            f"payload is for {payload.get('method')!r} on {payload.get('task')!r}, not {method!r} on {task!r}"
        )
    pt, meta = artifact_paths(policies_dir, method, task)
    write_durably(pt, lambda f: torch.save(dict(payload), f))
    doc = {"format": ARTIFACT_FORMAT, "method": method, "task": task, **dict(provenance)}
    write_durably(meta, lambda f: f.write((json.dumps(doc, indent=2, sort_keys=False) + "\n").encode()))
    return pt, meta


def task_dmps(dmps: Mapping[str, DMP], order: Sequence[str]) -> dict[str, DMP]:
    """``dmps`` restricted to and ordered by ``order``; PolicyArtifactError names a missing skill."""
    missing = [s for s in order if s not in dmps]
    if missing:
        raise PolicyArtifactError(f"no DMP for skills {missing}; have {sorted(dmps)}")
    return {s: dmps[s] for s in order}


for _method in BLEND_METHODS:
    register_loader(_method, load_blend_policy)
