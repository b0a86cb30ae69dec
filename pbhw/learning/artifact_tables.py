"""Markdown tables of the trained artifacts, made from their provenance JSON.

``docs/experiments.md`` holds them between ``<!-- BEGIN artifact tables -->`` and ``<!-- END
artifact tables -->``; a test holds that section equal to what this module makes from the shipped
``pbhw/policies``, so the figures there are the artifacts' own::

    python -m pbhw.learning.artifact_tables                  # print the tables
    python -m pbhw.learning.artifact_tables --write docs/experiments.md
    python -m pbhw.learning.artifact_tables --check docs/experiments.md   # exit 1 when stale
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from pbhw.errors import ConfigError
from pbhw.tasks import TASKS

BEGIN = "<!-- BEGIN artifact tables (python -m pbhw.learning.artifact_tables --write docs/experiments.md) -->"
END = "<!-- END artifact tables -->"
METHODS = ("blend-time", "blend-state", "no-blend", "baseline1", "baseline2")
"""The artifact folders tabled, in the order of ``pbhw train --method all``."""


def _minutes(seconds: Any) -> str:
    return "" if seconds is None else f"{float(seconds) / 60:.1f}"


def _commit(doc: dict[str, Any]) -> str:
    commit = str(doc.get("commit") or "")
    return commit[:8] + (" (dirty)" if commit.endswith("+dirty") else "")


def _rate(value: Any) -> str:
    return "" if value is None else f"{float(value):.2f}"


def policy_row(doc: dict[str, Any]) -> list[str]:
    """One artifact's row: method, task, how it was made, episodes, wall time, success, commit."""
    training, metrics = doc.get("training", {}), doc.get("metrics", {})
    refined = doc.get("final_skill_refined_in_chain")
    if doc.get("transferred_from"):
        made = f"{doc['transferred_from']} strategy over the task's skills"
        if refined:
            made += f"; final skill REPS-refined in this chain (kept iteration {refined['kept_iteration']})"
        episodes, wall, success = doc.get("trained_episodes", 0), doc.get("wall_s"), None
    elif doc["method"] == "baseline1":
        made = "skill set at its demonstrated durations"
        episodes, wall, success = 0, None, None
    elif doc["method"] == "baseline2":
        made = "REPS on the trigger times"
        episodes, wall = metrics.get("episodes"), doc.get("train_wall_s")
        success = metrics.get("last_iteration_success_rate")
    else:
        made = {"blend-time": "REPS on θ", "blend-state": "imitation, then SAC on s_t"}.get(doc["method"], "REPS")
        teacher = doc.get("teacher", {}).get("kind")
        made += f" (teacher: {teacher})" if teacher else ""
        episodes, wall = training.get("episodes"), training.get("training_wall_s")
        batches = training.get("per_batch_success") or []
        success = batches[-1] if batches else None
    return [doc["method"], doc["task"], made, str(episodes), _minutes(wall), _rate(success), _commit(doc)]


def skills_row(doc: dict[str, Any]) -> list[str]:
    """One skill set's row: task, trained skills, source, demonstrations, fit, REPS, wall, commit."""
    metrics = doc.get("metrics", {})
    rmse = metrics.get("reproduction_rel_rmse", {})
    fit = ", ".join(f"{s} {v['mean']:.2f}" for s, v in rmse.items())
    reps = metrics.get("reps", {})
    refined = ", ".join(f"{s} {len(v.get('mean_return_per_iteration', []))}" for s, v in reps.items())
    return [doc["task"], ", ".join(doc.get("trained_skills", [])), str(doc.get("transferred_from") or ""),
            str(doc.get("demonstrations", "")), fit, refined, _minutes(doc.get("wall_s")), _commit(doc)]  # fmt: skip


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return lines + ["| " + " | ".join(cell.replace("|", "\\|") for cell in row) + " |" for row in rows]


def _read(path: Path) -> dict[str, Any]:
    try:
        doc: dict[str, Any] = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError("artifact_tables.provenance", f"{path}: not readable JSON ({exc})") from exc
    return doc


def artifact_tables(policies_dir: Path) -> str:
    """The markdown of both tables (policies, then skill sets) for the artifacts in ``policies_dir``."""
    policies = [_read(p) for m in METHODS for t in TASKS if (p := policies_dir / m / f"{t}.json").is_file()]
    skills = [_read(p) for t in TASKS if (p := policies_dir / "skills" / f"{t}.json").is_file()]
    lines = ["Policies (success: the last training batch's, or baseline 2's last REPS iteration's):", ""]
    lines += _table(["method", "task", "made by", "episodes", "training [min]", "success", "commit"],
                    [policy_row(d) for d in policies])  # fmt: skip
    lines += ["", "Skill sets (fit: reproduction RMSE / amplitude per trained skill; REPS: iterations):", ""]
    lines += _table(["task", "trained", "transferred from", "demos", "fit", "REPS", "wall [min]", "commit"],
                    [skills_row(d) for d in skills])  # fmt: skip
    return "\n".join(lines) + "\n"


def replace_section(text: str, tables: str) -> str:
    """``text`` with the section between :data:`BEGIN` and :data:`END` replaced by ``tables``."""
    if BEGIN not in text or END not in text:
        raise ConfigError("artifact_tables.markers", f"the document needs the lines {BEGIN!r} and {END!r}")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{BEGIN}\n{tables}{END}{tail}"


def main(argv: list[str] | None = None) -> int:
    from pbhw.policy.interface import default_policies_dir

    parser = argparse.ArgumentParser(
        prog="python -m pbhw.learning.artifact_tables", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--policies", type=Path, default=None, help="artifacts folder (default: the shipped ones)")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--write", type=Path, metavar="MD", help="replace the tables' section in this document")
    group.add_argument("--check", type=Path, metavar="MD", help="exit 1 when this document's tables are stale")
    args = parser.parse_args(argv)
    tables = artifact_tables(args.policies or default_policies_dir())
    target = args.write or args.check
    if target is None:
        print(tables, end="")
        return 0
    text = target.read_text()
    updated = replace_section(text, tables)
    if args.check:
        if updated != text:
            print(
                f"{target}: the artifact tables are stale; run python -m pbhw.learning.artifact_tables --write {target}"
            )
            return 1
        return 0
    target.write_text(updated)
    return 0


if __name__ == "__main__":
    sys.exit(main())
