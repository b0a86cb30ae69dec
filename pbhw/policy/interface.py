"""The policy interface the evaluation runs, and the registry of methods by name.

A :class:`Policy` is what one evaluation trial drives: at the start of the trial
:meth:`Policy.reset` gets a :class:`PolicyContext` (task, trial index, seed, the ablation
mask, the policy period), then every policy step :meth:`Policy.act` gets the arm's state and
the blending state s_t (already masked by the ablation) and returns a :class:`PolicyAction`:
the desired end-effector acceleration a_t (3,) in [m/s^2], base frame, which the runner
tracks through the operational-space controller and the safety layer, and optionally the
blending ratios (one per primitive, for the logs and the Fig. 4 plots).

Methods are looked up by name (:func:`load_policy`). The paper's methods (``baseline1``,
``baseline2``, ``blend-time``, ``blend-state``, ``no-blend``) are trained artifacts (issue 4):
each is a file ``<policies>/<method>/<task>.pt`` with a metadata file
``<policies>/<method>/<task>.json`` (``{"format": "pbhw-policy", "method": ..., "task": ...}``)
written by ``pbhw train``. A missing artifact raises :class:`PolicyUnavailableError` naming
the file and the command that creates it; an artifact trained for another task raises
:class:`PolicyArtifactError`. The loaders themselves are registered by the training code
(:func:`register_loader`); none is invented here.

``scripted`` is an extra, honest reference: a scripted expert that presses the task's contact
part (found through the sensing state) until success. It is *not* one of the paper's methods;
it exists so that the runner can be demonstrated and tested before the learned policies are.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from pbhw.errors import InvalidArgumentError, PbhwError
from pbhw.samples import FloatArray, RobotState
from pbhw.sensing.blending_state import AblationMask, BlendingState
from pbhw.tasks import TASKS

PAPER_METHODS = ("baseline1", "baseline2", "blend-time", "blend-state", "no-blend")
"""The paper's methods (Table II), in table order."""
SCRIPTED = "scripted"
METHODS = (*PAPER_METHODS, SCRIPTED)
DEFAULT_METHOD = "blend-state"
ARTIFACT_FORMAT = "pbhw-policy"


class PolicyError(PbhwError):
    """A policy cannot be used for the requested evaluation."""


class PolicyUnavailableError(PolicyError):
    """The trained artifact of a method is not there (yet)."""


class PolicyArtifactError(PolicyError):
    """A policy artifact is malformed or was trained for another task or method."""


@dataclass(frozen=True)
class PolicyContext:
    """What a policy is told at the start of a trial.

    Attributes:
        task: The task (``open_cap``, ``turn_dial``, ``turn_breaker``).
        trial: Trial index within its task x method x ablation group.
        seed: The trial's seed (for stochastic policies).
        ablation: Which entries of s_t the policy sees (the runner zeroes the others).
        period_s: Policy period in [s] (act is called this often).
    """

    task: str
    trial: int
    seed: int
    ablation: AblationMask = field(default_factory=AblationMask)
    period_s: float = 0.01


@dataclass(frozen=True)
class PolicyAction:
    """One policy output.

    Attributes:
        a_des_m_s2: Desired end-effector linear acceleration (3,) in [m/s^2], base frame.
        ratios: Blending ratios by primitive name (each in [0, 1]), for logging; may be empty.
    """

    a_des_m_s2: FloatArray
    ratios: dict[str, float] = field(default_factory=dict)


@runtime_checkable
class Policy(Protocol):
    """What the evaluation runner drives (see the module docstring)."""

    @property
    def name(self) -> str:
        """The method name (one of :data:`METHODS`)."""
        ...

    @property
    def primitives(self) -> tuple[str, ...]:
        """Names of the blending ratios :meth:`act` reports, in a fixed order (may be empty)."""
        ...

    def check_artifact(self, task: str) -> None:
        """Raise :class:`PolicyArtifactError` unless this policy was made for ``task``."""
        ...

    def reset(self, context: PolicyContext) -> None:
        """Start a trial."""
        ...

    def act(self, state: RobotState, s_t: BlendingState) -> PolicyAction:
        """The action for this policy step."""
        ...


# -- artifacts and the registry ------------------------------------------------------------------


def default_policies_dir() -> Path:
    """Where the shipped trained policies live (``pbhw/policies``)."""
    return Path(str(resources.files("pbhw") / "policies"))


def artifact_paths(policies_dir: str | Path, method: str, task: str) -> tuple[Path, Path]:
    """The artifact file and its metadata file of ``method`` on ``task``."""
    base = Path(policies_dir) / method
    return base / f"{task}.pt", base / f"{task}.json"


def train_command(method: str, task: str) -> str:
    """The command that creates a method's artifact for a task."""
    return f"pbhw train --method {method} --task {task}"


PolicyLoader = Callable[[Path, dict[str, object]], Policy]
"""Builds a policy from an artifact file and its (already checked) metadata."""
_LOADERS: dict[str, PolicyLoader] = {}
_LOADER_MODULES: dict[str, str] = {
    "baseline1": "pbhw.policy.skill_sequence_policy",
    "baseline2": "pbhw.policy.skill_sequence_policy",
    "blend-time": "pbhw.policy.blend_policy",
    "blend-state": "pbhw.policy.blend_policy",
    "no-blend": "pbhw.policy.no_blend",
}
"""Module that registers a method's loader when imported (imported on first use)."""


def register_loader(method: str, loader: PolicyLoader) -> None:
    """Register the loader of a paper method's artifacts (done by the training code)."""
    if method not in PAPER_METHODS:
        raise InvalidArgumentError(f"{method!r} is not one of the paper's methods {list(PAPER_METHODS)}")
    _LOADERS[method] = loader


def check_method(method: str) -> None:
    """Raise :class:`PolicyError` for an unknown method name."""
    if method not in METHODS:
        raise PolicyError(f"unknown method {method!r}; valid: {list(METHODS)} (or 'all')")


def read_artifact_metadata(policies_dir: str | Path, method: str, task: str) -> tuple[Path, dict[str, object]]:
    """The artifact path and its metadata, checked against ``method`` and ``task``.

    Raises:
        PolicyUnavailableError: the artifact or its metadata file does not exist.
        PolicyArtifactError: the metadata is malformed or names another task or method.
    """
    check_method(method)
    artifact, meta_path = artifact_paths(policies_dir, method, task)
    for path in (artifact, meta_path):
        if not path.exists():
            raise PolicyUnavailableError(
                f"method {method!r} on task {task!r}: trained artifact {path} not found; "
                f"create it with `{train_command(method, task)}` (or pass --policies DIR)"
            )
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise PolicyArtifactError(f"{meta_path}: not a readable policy metadata file ({exc})") from exc
    if not isinstance(meta, dict) or meta.get("format") != ARTIFACT_FORMAT:
        raise PolicyArtifactError(f"{meta_path}: not a {ARTIFACT_FORMAT} metadata file")
    check_artifact_metadata(meta, method, task, meta_path)
    return artifact, meta


def check_artifact_metadata(meta: dict[str, object], method: str, task: str, where: str | Path) -> None:
    """Raise :class:`PolicyArtifactError` unless ``meta`` is for ``method`` on ``task``."""
    if meta.get("task") != task:
        raise PolicyArtifactError(
            f"{where}: policy artifact was trained for task {meta.get('task')!r}, not {task!r}; "
            f"use the {task} artifact (`{train_command(method, task)}`)"
        )
    if meta.get("method") != method:
        raise PolicyArtifactError(f"{where}: policy artifact is for method {meta.get('method')!r}, not {method!r}")


def load_policy(method: str, task: str, policies_dir: str | Path | None = None) -> Policy:
    """The policy of ``method`` for ``task``, its artifact checked against the task.

    Raises:
        PolicyError: unknown method or task; PolicyUnavailableError: no artifact (or no loader
        for it yet); PolicyArtifactError: the artifact does not match the task.
    """
    check_method(method)
    if task not in TASKS:
        raise PolicyError(f"unknown task {task!r}; valid: {list(TASKS)}")
    if method == SCRIPTED:
        policy: Policy = ScriptedPressPolicy()
        policy.check_artifact(task)
        return policy
    artifact, meta = read_artifact_metadata(policies_dir or default_policies_dir(), method, task)
    if method not in _LOADERS and method in _LOADER_MODULES:
        import importlib

        importlib.import_module(_LOADER_MODULES[method])
    loader = _LOADERS.get(method)
    if loader is None:
        raise PolicyUnavailableError(
            f"method {method!r}: artifact {artifact} exists but no loader is registered for it in this "
            "installation (a method's loader module registers it with pbhw.policy.interface.register_loader)"
        )
    policy = loader(artifact, meta)
    policy.check_artifact(task)
    return policy


# -- the scripted expert reference -----------------------------------------------------------------


@dataclass(frozen=True)
class ScriptedPressConfig:
    """Parameters of :class:`ScriptedPressPolicy` (lengths in [m], speeds in [m/s]).

    Attributes:
        hover_height_m: Height above the near-plane object estimate to align at.
        far_height_m: Height above the far-plane estimate when only that is known.
        align_tol_m: Horizontal error below which the descent starts.
        press_depth_m: How far below the near estimate the press target goes.
        press_speed_m_s: Descent speed of the press target.
        gain_per_s: Position error to desired velocity (v_des = gain * error).
        max_speed_m_s: Clip of the desired speed.
        kd_per_s: Velocity tracking gain (a = kd (v_des - v)).
        max_accel_m_s2: Clip of the acceleration norm.
        press_force_limit_N: Above this contact force |f_c| the press stops going deeper.
    """

    hover_height_m: float = 0.03
    far_height_m: float = 0.15
    align_tol_m: float = 0.004
    press_depth_m: float = 0.03
    press_speed_m_s: float = 0.06
    gain_per_s: float = 5.0
    max_speed_m_s: float = 0.25
    kd_per_s: float = 20.0
    max_accel_m_s2: float = 3.0
    press_force_limit_N: float = 12.0


class ScriptedPressPolicy:
    """Scripted expert reference (not one of the paper's methods).

    From s_t only: with a near-plane estimate g_obj^n (= p_EE + d^n, the last valid one) it
    aligns above it at ``hover_height_m``; once aligned on a valid reading it latches that
    point and lowers a target at ``press_speed_m_s`` to ``press_depth_m`` below the part the
    finger acts on (the cap's push tab, the dial's fin, the breaker's rocker), pressing until
    the runner sees success. With only a far-plane estimate (g_obj^f = p_EE + d^f) it moves
    ``far_height_m`` above that; before any estimate it hovers where it is. Targets are
    tracked with a speed-limited velocity servo (no learned component).
    Its "blending ratios" are the one-hot phase (approach, align, press), logged like a
    learned policy's ratios.
    """

    PHASES = ("hover", "approach", "align", "press")

    def __init__(self, config: ScriptedPressConfig | None = None) -> None:
        self.config = config or ScriptedPressConfig()
        self._context = PolicyContext(task=TASKS[0], trial=0, seed=0)
        self._hold: FloatArray | None = None
        self._press_from: FloatArray | None = None
        self._press_t0 = 0.0
        self._last: tuple[float, FloatArray] | None = None
        self._v = np.zeros(3)
        self._g_n: FloatArray | None = None  # last near / far object estimates [m], base frame
        self._g_f: FloatArray | None = None

    @property
    def name(self) -> str:
        return SCRIPTED

    @property
    def primitives(self) -> tuple[str, ...]:
        return self.PHASES

    def check_artifact(self, task: str) -> None:
        """Scripted: there is no artifact; every known task is supported."""
        if task not in TASKS:
            raise PolicyArtifactError(f"scripted policy: unknown task {task!r}; valid: {list(TASKS)}")

    def reset(self, context: PolicyContext) -> None:
        self.check_artifact(context.task)
        self._context = context
        self._hold = None
        self._press_from = None
        self._press_t0 = 0.0
        self._last = None
        self._v = np.zeros(3)
        self._g_n = None
        self._g_f = None

    def _dt(self, t_s: float) -> float:
        return 0.0 if self._last is None else max(0.0, t_s - self._last[0])

    def _velocity(self, t_s: float, p: FloatArray) -> FloatArray:
        """End-effector velocity [m/s] by finite differences of p between steps, low-passed."""
        if self._last is not None and t_s > self._last[0]:
            raw = (p - self._last[1]) / (t_s - self._last[0])
            self._v = self._v + 0.5 * (raw - self._v)
        self._last = (t_s, p.copy())
        return self._v

    def _track(self, p: FloatArray, v: FloatArray, target: FloatArray) -> FloatArray:
        cfg = self.config
        v_des = cfg.gain_per_s * (target - p)
        speed = float(np.linalg.norm(v_des))
        if speed > cfg.max_speed_m_s:
            v_des *= cfg.max_speed_m_s / speed
        a = cfg.kd_per_s * (v_des - v)
        norm = float(np.linalg.norm(a))
        return a if norm <= cfg.max_accel_m_s2 else a * (cfg.max_accel_m_s2 / norm)

    def act(self, state: RobotState, s_t: BlendingState) -> PolicyAction:
        cfg = self.config
        p = state.O_T_EE[:3, 3]
        step_s = self._dt(state.time)
        v = self._velocity(state.time, p)
        if self._hold is None:
            self._hold = p.copy()
        d_n, d_f = s_t["d_n"], s_t["d_f"]
        if d_n.valid:
            self._g_n = p + d_n.value
        if d_f.valid:
            self._g_f = p + d_f.value
        phase: str
        if self._press_from is not None:
            phase = "press"
            f_c = s_t["f_c"]
            if f_c.valid and float(np.linalg.norm(f_c.value)) > cfg.press_force_limit_N:
                self._press_t0 += step_s  # force-limited: stop going deeper
            depth = min(cfg.press_speed_m_s * (state.time - self._press_t0), cfg.hover_height_m + cfg.press_depth_m)
            target = self._press_from - np.array([0.0, 0.0, depth])
        elif self._g_n is not None:
            target = self._g_n + np.array([0.0, 0.0, cfg.hover_height_m])
            err = target - p
            if float(np.linalg.norm(err[:2])) > 0.01:  # align horizontally before descending
                target[2] = max(target[2], p[2])
            phase = "align"
            if d_n.valid and np.linalg.norm(err[:2]) < cfg.align_tol_m and abs(err[2]) < 2 * cfg.align_tol_m:
                self._press_from, self._press_t0 = target.copy(), state.time
                phase = "press"
        elif self._g_f is not None:
            phase = "approach"
            target = self._g_f + np.array([0.0, 0.0, cfg.far_height_m])
        else:
            phase = "hover"
            target = self._hold
        if phase != "hover":
            self._hold = p.copy()
        return PolicyAction(self._track(p, v, target), {k: float(k == phase) for k in self.PHASES})
