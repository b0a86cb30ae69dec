"""A demonstration file read back (:class:`RecordedDemonstration`, :func:`load_demonstration`,
:func:`load_demonstrations`): the trial-log HDF5 file that
:func:`pbhw.learning.demonstrator.record_demonstration` writes (``method="demonstration"``),
its skill segments, the acceleration to imitate (:meth:`RecordedDemonstration.action`), one skill
cut out for regression (:meth:`RecordedDemonstration.skill_demonstration`), and the segments of
a free-drive recording without marks found from its features (:func:`segment_by_features`).
The file layout and why: docs/training.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from pbhw.errors import ConfigError
from pbhw.evaluation.trial_log import read_trial
from pbhw.policy.demonstration import Demonstration
from pbhw.samples import FloatArray
from pbhw.sensing.blending_state import ENTRIES, SIZES
from pbhw.tasks import SUCCESS_THRESHOLD, task_skills

ActionKind = Literal["commanded", "measured", "equivalent", "press"]
"""Which acceleration a demonstration's regression target is (:meth:`RecordedDemonstration.action`)."""


@dataclass
class RecordedDemonstration:
    """A demonstration file read back (see the module docstring for the fields and units)."""

    path: Path
    attrs: dict[str, Any]
    robot: dict[str, FloatArray]
    state: dict[str, FloatArray]
    progress: FloatArray
    segments: dict[str, tuple[int, int]] = field(default_factory=dict)

    @property
    def task(self) -> str:
        return str(self.attrs["task"])

    @property
    def success(self) -> bool:
        return bool(self.attrs["success"])

    @property
    def period_s(self) -> float:
        """Control period of the recording [s]."""
        return float(np.median(np.diff(self.robot["time_s"])))

    def action(self, kind: ActionKind = "commanded") -> FloatArray:
        """The acceleration to imitate (N, 3) [m/s²]:

        * ``"commanded"``: the operator's command (sim only);
        * ``"measured"``: the measured ÿ (the recorded velocity differentiated) — the free-space
          skills' target: there the equivalent's Λ⁻¹ f_c term is only the force sensor's noise
          and bias, which, integrated twice, cost several % of the path;
        * ``"equivalent"``: the free-drive equivalent ÿ − Λ⁻¹ f_c (f_c is the force of the
          environment on the end effector, up when pressing down; ÿ by differentiating the
          recorded velocity) — what reproduces the motion *and* the contact force;
        * ``"press"``: the equivalent along z (the push into the part) but the measured ÿ
          laterally (x, y). Laterally the part's reaction is not something to push against: the
          cap's tab shoves the finger +x as the lid tips, the operator's stiff hold answered with
          a −x push, and a primitive that replays that push where the tab does not shove drifts
          off the tab. The lateral hold comes from the primitive's own spring instead
          (:data:`pbhw.learning.skill_fitting.CONTACT_ALPHA_Z`). Measured figures for each choice:
          docs/experiments.md."""
        if kind == "commanded":
            return np.asarray(self.robot["a_cmd_m_s2"], dtype=float)
        ydd = np.gradient(self.robot["v_ee_m_s"], self.period_s, axis=0)
        eq = np.asarray(ydd - self.robot["a_ext_m_s2"], dtype=float)
        if kind == "measured":
            return np.asarray(ydd, dtype=float)
        if kind == "equivalent":
            return eq
        if kind == "press":
            return np.concatenate([ydd[:, :2], eq[:, 2:]], axis=1)
        valid = "commanded, measured, equivalent, press"
        raise ConfigError("demonstration.action", f"unknown action {kind!r}; valid: {valid}")

    def skill_demonstration(
        self,
        skill: str,
        period_s: float = 0.01,
        action: ActionKind = "commanded",
    ) -> Demonstration:
        """One skill's part as a :class:`pbhw.policy.demonstration.Demonstration` sampled every ``period_s``
        [s] (box-averaged over each period; positions and features taken at the sample).

        ``features`` hold every blending-state entry's raw value, plus ``<entry>_valid``
        (0/1) so the caller can neutralise invalid samples the way the closed loop does;
        ``final_features`` the values at the tick that ended the segment (goals).
        """
        if skill not in self.segments:
            raise ConfigError("demonstration.skill", f"{self.path}: no {skill!r} segment; has {sorted(self.segments)}")
        i0, i1 = self.segments[skill]
        step = max(1, round(period_s / self.period_s))
        idx = np.arange(i0, i1, step)
        acc = self.action(action)[i0:i1]
        n = len(idx)
        acc_avg = np.array([acc[k * step : (k + 1) * step].mean(axis=0) for k in range(n)])
        feats: dict[str, FloatArray] = {}
        for name in ENTRIES:
            feats[name] = np.asarray(self.state[name][idx], dtype=float).reshape(n, SIZES[name])
            feats[f"{name}_valid"] = np.asarray(self.state[f"{name}_valid"][idx], dtype=float).reshape(n, 1)
        # The tick that ended the segment (the skill switch; for contact the touch tick, whose
        # force is the goal f_g: the last sample above lies up to a period before it).
        i_end = min(i1, len(self.robot["time_s"]) - 1)
        final: dict[str, FloatArray] = {}
        for name in ENTRIES:
            final[name] = np.asarray(self.state[name][i_end], dtype=float).reshape(SIZES[name])
            final[f"{name}_valid"] = np.asarray(self.state[f"{name}_valid"][i_end], dtype=float).reshape(1)
        return Demonstration(
            dt_s=step * self.period_s,
            y=np.asarray(self.robot["p_ee_m"][idx], dtype=float),
            features=feats,
            yd=np.asarray(self.robot["v_ee_m_s"][idx], dtype=float),
            ydd=acc_avg,
            final_features=final,
        )


def load_demonstration(path: str | Path) -> RecordedDemonstration:
    """Read a demonstration file written by :func:`record_demonstration`."""
    raw = read_trial(path)
    attrs = raw["attrs"]
    if attrs.get("method") != "demonstration":
        raise ConfigError("demonstration", f"{path}: not a demonstration log (method={attrs.get('method')!r})")
    segs = {k: (int(v[0]), int(v[1])) for k, v in dict(attrs.get("segments", {})).items()}
    return RecordedDemonstration(Path(path), attrs, raw["robot"], raw["state"], raw["reward"]["progress"], segs)


def load_demonstrations(directory: str | Path, only_successful: bool = True) -> list[RecordedDemonstration]:
    """All ``demo_*.h5`` files in ``directory`` in name order (by default successful ones only)."""
    demos = [load_demonstration(p) for p in sorted(Path(directory).glob("demo_*.h5"))]
    return [d for d in demos if d.success or not only_successful]


def segment_by_features(
    demo: RecordedDemonstration,
    hover_m: float = 0.04,
    contact_force_N: float = 2.5,
) -> dict[str, tuple[int, int]]:
    """Skill segments of a free-drive recording without marks, from its features:

    * reach: from the start until the end effector is within ``hover_m`` [m] of the tracked
      near-plane object in the horizontal plane and its speed is low (< 2 cm/s);
    * adjust: from there until it is below the height it had at the end of reach by 2/3 of
      the way to the part (the near object's height);
    * contact: until |f_c| first reaches ``contact_force_N`` [N];
    * final: until the reward progress first exceeds the task's success threshold.

    Returns the segments found (missing ones are left out)."""
    skills = task_skills(demo.task)
    p, v = demo.robot["p_ee_m"], demo.robot["v_ee_m_s"]
    g = demo.state["g_obj_n_m"]
    n = len(p)
    speed = np.linalg.norm(v, axis=1)
    lateral = np.linalg.norm((g - p)[:, :2], axis=1)
    near = np.flatnonzero(np.isfinite(lateral) & (lateral < hover_m) & (speed < 0.02))
    if not near.size:
        return {}
    i_adj = int(near[0])
    segs: dict[str, tuple[int, int]] = {"reach": (0, i_adj)}
    z_goal = g[i_adj, 2] + 0.015
    z_start = p[i_adj, 2]
    below = np.flatnonzero(p[i_adj:, 2] < z_start - 2.0 / 3.0 * (z_start - z_goal))
    if not below.size:
        return segs
    i_con = i_adj + int(below[0])
    segs["adjust"] = (i_adj, i_con)
    f = np.linalg.norm(demo.state["f_c"], axis=1)
    touch = np.flatnonzero(f[i_con:] >= contact_force_N)
    if not touch.size:
        return segs
    i_fin = i_con + int(touch[0])
    segs["contact"] = (i_con, i_fin)
    done = np.flatnonzero(demo.progress[i_fin:] > SUCCESS_THRESHOLD[demo.task])
    segs[skills[-1]] = (i_fin, i_fin + int(done[0]) + 1 if done.size else n)
    return segs
