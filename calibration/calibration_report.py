"""The report of a calibration run: ``<name>_report.md`` with its figures, tables and plots.

Every camera calibration command writes one beside its calibration file, so that what was
measured, how well, and from which views can be read without opening JSON.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt


@dataclass
class Table:
    """A markdown table: a caption, a header and rows of already formatted cells."""

    caption: str
    header: Sequence[str]
    rows: Sequence[Sequence[str]] = field(default_factory=list)

    def markdown(self) -> str:
        lines = [f"**{self.caption}**", "", "| " + " | ".join(self.header) + " |"]
        lines.append("|" + "|".join("---" for _ in self.header) + "|")
        lines.extend("| " + " | ".join(str(c) for c in row) + " |" for row in self.rows)
        return "\n".join(lines) + "\n"


def _fmt(value: object) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def write_report(
    path: str | Path, title: str, summary: dict[str, object], tables: Sequence[Table] = (), plots: Sequence[Path] = ()
) -> Path:
    """Write the markdown report to ``path``; plots are linked relative to it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    parts = [
        f"# {title}\n",
        Table("Summary", ("figure", "value"), [(k, _fmt(v)) for k, v in summary.items()]).markdown(),
    ]
    parts.extend(t.markdown() for t in tables)
    parts.extend(f"![{p.stem}]({p.name})\n" for p in plots)
    path.write_text("\n".join(parts))
    return path


def plot_per_view_errors(
    path: str | Path, per_view_rms_px: dict[int, float], rejected_rms_px: dict[int, float], title: str
) -> Path:
    """Bar chart of the per-view RMS reprojection errors, rejected views in red."""
    path = Path(path)
    fig, ax = plt.subplots(figsize=(7, 3))
    kept = sorted(per_view_rms_px)
    ax.bar(kept, [per_view_rms_px[i] for i in kept], color="tab:blue", label="used")
    if rejected_rms_px:
        rej = sorted(rejected_rms_px)
        ax.bar(rej, [rejected_rms_px[i] for i in rej], color="tab:red", label="rejected (outlier)")
    ax.set_xlabel("view")
    ax.set_ylabel("RMS reprojection error [px]")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
