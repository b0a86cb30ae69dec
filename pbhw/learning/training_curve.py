"""Training curves (the paper's Fig. 5: success rate against episodes) and the JSON training
checkpoints every learner resumes from (:mod:`pbhw.learning.time_blend_training`,
:mod:`pbhw.learning.state_blend_training`, :mod:`pbhw.learning.no_blend_training`).

A curve is one row per episode (index, success, return, duration, peak acceleration, and the
batch / iteration it belonged to); :meth:`TrainingCurve.success_rate` is the success rate over
a trailing window of episodes. :meth:`TrainingCurve.save` writes ``<stem>.csv``,
``<stem>.json`` and ``<stem>.png`` (matplotlib, Agg backend).

Checkpoints are JSON documents (no pickle) written durably: a temporary name, fsync, rename,
so an interrupted run resumes from the last complete checkpoint.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pbhw.durable_file import write_text_durably
from pbhw.errors import ConfigError

__all__ = ["TrainingCurve", "read_checkpoint", "write_checkpoint"]

_COLUMNS = ("episode", "group", "success", "return", "progress", "duration_s", "peak_accel_m_s2", "cause")


@dataclass
class TrainingCurve:
    """Per-episode training record of one method on one task.

    Attributes:
        method, task: What was trained.
        rows: One dict per episode with the keys of ``_COLUMNS``.
    """

    method: str
    task: str
    rows: list[dict[str, Any]] = field(default_factory=list)

    def add(self, group: int, result: Any) -> None:
        """Append an :class:`pbhw.learning.training_episode.EpisodeResult` of batch / iteration ``group``."""
        self.rows.append(
            {
                "episode": len(self.rows),
                "group": int(group),
                "success": bool(result.success),
                "return": float(result.ret),
                "progress": float(result.progress),
                "duration_s": float(result.duration_s),
                "peak_accel_m_s2": [float(a) for a in result.max_accel_m_s2],
                "cause": str(result.cause),
            }
        )

    def success_rate(self, window: int = 10) -> list[float]:
        """Success rate over the trailing ``window`` episodes, one value per episode."""
        s = np.array([r["success"] for r in self.rows], dtype=float)
        out = [float(s[max(0, i + 1 - window) : i + 1].mean()) for i in range(len(s))]
        return out

    def group_success(self) -> list[tuple[int, int, float]]:
        """Per batch / iteration: (group, episodes so far at its end, its success rate)."""
        out: list[tuple[int, int, float]] = []
        groups = sorted({int(r["group"]) for r in self.rows})
        for g in groups:
            succ = [r["success"] for r in self.rows if r["group"] == g]
            last = max(i for i, r in enumerate(self.rows) if r["group"] == g)
            out.append((g, last + 1, float(np.mean(succ))))
        return out

    def to_json(self) -> dict[str, Any]:
        return {"method": self.method, "task": self.task, "rows": self.rows}

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> TrainingCurve:
        return cls(str(doc["method"]), str(doc["task"]), list(doc["rows"]))

    def save(self, stem: str | Path, window: int = 10) -> list[Path]:
        """Write ``<stem>.csv``, ``<stem>.json`` and ``<stem>.png``; returns the paths."""
        stem = Path(stem)
        stem.parent.mkdir(parents=True, exist_ok=True)
        csv_path, json_path, png_path = (stem.parent / f"{stem.name}{s}" for s in (".csv", ".json", ".png"))
        rates = self.success_rate(window)
        with csv_path.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow([*_COLUMNS, f"success_rate_{window}"])
            for row, rate in zip(self.rows, rates, strict=True):
                w.writerow([*(row[c] if c != "peak_accel_m_s2" else " ".join(f"{a:.4f}" for a in row[c])
                              for c in _COLUMNS), f"{rate:.4f}"])  # fmt: skip
        json_path.write_text(json.dumps({**self.to_json(), f"success_rate_{window}": rates}, indent=1) + "\n")
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 3.5))
        episodes = np.arange(1, len(self.rows) + 1)
        ax.plot(episodes, rates, label=f"success rate (last {window})")
        groups = self.group_success()
        if len(groups) > 1:
            ax.plot([g[1] for g in groups], [g[2] for g in groups], "o--", ms=3, label="per batch")
        ax.set_xlabel("episodes")
        ax.set_ylabel("success rate")
        ax.set_ylim(-0.02, 1.02)
        ax.set_title(f"{self.method} on {self.task}")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right")
        fig.tight_layout()
        fig.savefig(png_path, dpi=120)
        plt.close(fig)
        return [csv_path, json_path, png_path]


def write_checkpoint(path: str | Path, doc: dict[str, Any]) -> Path:
    """Write a JSON checkpoint durably (temporary name, fsync, rename)."""
    return write_text_durably(path, json.dumps(doc))


def read_checkpoint(path: str | Path, kind: str, task: str) -> dict[str, Any]:
    """A checkpoint written by :func:`write_checkpoint`; it must be of ``kind`` for ``task``
    (ConfigError naming both otherwise, e.g. a resume into another method's folder)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError("train.resume", f"{path}: not a readable training checkpoint ({exc})") from exc
    if doc.get("kind") != kind or doc.get("task") != task:
        raise ConfigError(
            "train.resume",
            f"{path} is a checkpoint of {doc.get('kind')!r} on {doc.get('task')!r}, not {kind!r} on {task!r}",
        )
    return dict(doc)
