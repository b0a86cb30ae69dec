"""Evaluation reports, built from the trial logs of a run directory only.

* ``results.json``: one row per task x method x ablation (``task``, ``method``, ``ablation``,
  ``trials``, ``successes``, ``success_rate``, ``wilson95`` [low, high], ``max_accel_mean`` and
  ``max_accel_std`` ([x, y, z] in m/s^2), ``duration_mean_s``, ``duration_std_s`` (over all
  trials), ``success_duration_mean_s``, ``success_duration_std_s`` (over the successes; null
  where there is none), ``seed``, plus ``failures`` by cause), with the run's config and
  commit. Nothing in it depends on wall time or on the worker count, so the same seed gives
  the same file.
* ``report.md``: Table II (per method), Fig. 6 (success per task and method), Table III (per
  ablation) and the failed trials with their causes.
* ``plots/``: per-trial sensor values against blending ratios (Fig. 4 style), success bars per
  task and method (Fig. 6 style), end-effector acceleration profiles.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from pbhw.evaluation.manifest import EvalConfig, RunDir, ablation_slug, write_json_atomic
from pbhw.evaluation.metrics import TrialOutcome, summarize
from pbhw.evaluation.protocol import PHASES
from pbhw.evaluation.trial_log import read_trial, read_trial_attrs

RESULTS_FORMAT = "pbhw-eval-results"


def load_outcomes(run: RunDir) -> dict[tuple[str, str, str], list[tuple[TrialOutcome, str]]]:
    """Per group, each trial's outcome and log path, in trial order (from the logs' attributes;
    the streams are not read)."""
    groups: dict[tuple[str, str, str], list[tuple[TrialOutcome, str]]] = {g: [] for g in run.config.groups()}
    for spec in run.config.specs(run.path):
        attrs = read_trial_attrs(spec.log_path)
        outcome = TrialOutcome(
            success=bool(attrs["success"]),
            duration_s=float(attrs["duration_s"]),
            max_accel_m_s2=np.asarray(attrs["max_accel_m_s2"], dtype=float),
            cause=str(attrs["cause"]),
        )
        groups[(spec.task, spec.method, spec.ablation)].append((outcome, spec.log_path))
    return groups


def results_rows(run: RunDir) -> list[dict[str, Any]]:
    """The rows of results.json."""
    rows = []
    for (task, method, ablation), trials in load_outcomes(run).items():
        outcomes = [o for o, _ in trials]
        s = summarize(outcomes)
        failures: dict[str, int] = {}
        for o in outcomes:
            if not o.success:
                failures[o.cause or "failed"] = failures.get(o.cause or "failed", 0) + 1
        rows.append(
            {
                "task": task,
                "method": method,
                "ablation": ablation,
                "trials": s.trials,
                "successes": s.successes,
                "success_rate": s.success_rate,
                "wilson95": [s.wilson95[0], s.wilson95[1]],
                "max_accel_mean": [float(x) for x in s.max_accel_mean],
                "max_accel_std": [float(x) for x in s.max_accel_std],
                "duration_mean_s": s.duration_mean_s,
                "duration_std_s": s.duration_std_s,
                "success_duration_mean_s": _finite(s.success_duration_mean_s),
                "success_duration_std_s": _finite(s.success_duration_std_s),
                "seed": run.config.seed,
                "failures": dict(sorted(failures.items())),
            }
        )
    return rows


def write_results(run: RunDir) -> Path:
    """Write ``results.json``; returns its path."""
    rows = results_rows(run)
    path = run.path / "results.json"
    write_json_atomic(
        path, {"format": RESULTS_FORMAT, "commit": run.commit, "config": run.config.to_json(), "rows": rows}
    )
    return path


def _finite(x: float) -> float | None:
    """``x``, or None (JSON null) where it is NaN."""
    return None if math.isnan(x) else x


def _seconds(mean_s: float | None, std_s: float | None) -> str:
    return "-" if mean_s is None or std_s is None else f"{mean_s:.2f} ± {std_s:.2f}"


def _vec(v: list[float]) -> str:
    return "[" + ", ".join(f"{x:.2f}" for x in v) + "]"


def _calibration_line(run: RunDir) -> str:
    """Where the cameras' calibrations came from, naming the files filled in from the sim's
    ground truth because the folder lacked them."""
    filled = sorted({name for spec in run.config.specs(run.path)
                     for name in read_trial_attrs(spec.log_path).get("calibration_filled", [])})  # fmt: skip
    folder = run.config.calibration_dir
    if folder is None:
        return "the simulator's ground truth (no --calibration)" if filled else "none used"
    if not filled:
        return f"`{folder}`"
    names = ", ".join(f"`{n}`" for n in filled)
    return f"`{folder}`, with {names} missing there: filled from the simulator's ground truth"


def write_report(run: RunDir, rows: list[dict[str, Any]], plots: list[Path], wall_s: float | None = None) -> Path:
    """Write ``report.md`` from the rows of results.json; returns its path."""
    cfg = run.config
    lines = [
        "# pbhw evaluation report",
        "",
        f"- rig: `{cfg.rig}`; seed {cfg.seed}; {cfg.trials} trials per task x method x ablation",
        f"- commit: `{run.commit}`; run fingerprint `{cfg.fingerprint}`",
        f"- protocol: time limit {cfg.protocol.time_limit_s} s, success held {cfg.protocol.success_hold_s} s, "
        f"policy period {cfg.protocol.policy_period_s * 1e3:.0f} ms",
    ]
    lines.append(f"- camera calibration: {_calibration_line(run)}")
    if run.set_aside:
        lines.append(f"- trial logs set aside on resume and redone: {len(run.set_aside)} (see the manifest)")
    if "scripted" in cfg.methods:
        lines.append(
            "- `scripted` is a scripted expert reference (press the contact part), not one of the paper's methods"
        )
    if wall_s is not None:
        lines.append(f"- wall time of this invocation: {wall_s:.1f} s")
    lines += [
        "",
        "## Table II: success, maximum end-effector acceleration, duration",
        "",
        "| task | method | ablation | success | 95 % Wilson | max accel x, y, z mean [m/s²] | std [m/s²] "
        "| duration, all trials [s] | duration, successes [s] |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        lo, hi = r["wilson95"]
        lines.append(
            f"| {r['task']} | {r['method']} | {r['ablation']} | {r['successes']}/{r['trials']} "
            f"({100 * r['success_rate']:.0f} %) | [{lo:.2f}, {hi:.2f}] | {_vec(r['max_accel_mean'])} | "
            f"{_vec(r['max_accel_std'])} | {_seconds(r['duration_mean_s'], r['duration_std_s'])} | "
            f"{_seconds(r['success_duration_mean_s'], r['success_duration_std_s'])} |"
        )
    lines += [
        "",
        "Duration over all trials counts a failure with the time it ended (a timeout at the time limit, "
        "a reflex or safety stop when the arm stopped); over the successes it is the time a success takes.",
        "",
        "## Fig. 6: success rate per task and method",
        "",
    ]
    lines.append("| method | " + " | ".join(cfg.tasks) + " |")
    lines.append("| --- |" + " --- |" * len(cfg.tasks))
    for method in cfg.methods:
        cells = []
        for task in cfg.tasks:
            sel = [r for r in rows if r["task"] == task and r["method"] == method and r["ablation"] == cfg.ablations[0]]
            cells.append(f"{100 * sel[0]['success_rate']:.0f} %" if sel else "-")
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    if len(cfg.ablations) > 1:
        lines += ["", "## Table III: success rate per ablation", ""]
        lines.append("| task | method | " + " | ".join(cfg.ablations) + " |")
        lines.append("| --- | --- |" + " --- |" * len(cfg.ablations))
        for task in cfg.tasks:
            for method in cfg.methods:
                cells = []
                for a in cfg.ablations:
                    sel = [r for r in rows if r["task"] == task and r["method"] == method and r["ablation"] == a]
                    cells.append(f"{100 * sel[0]['success_rate']:.0f} %" if sel else "-")
                lines.append(f"| {task} | {method} | " + " | ".join(cells) + " |")
    lines += ["", "## Failures", ""]
    failed = False
    for group, trials in load_outcomes(run).items():
        for i, (o, path) in enumerate(trials):
            if not o.success:
                failed = True
                detail = read_trial_attrs(path).get("cause_detail", "")
                lines.append(
                    f"- {'/'.join(group)} trial {i}: **{o.cause}** {detail} (`{Path(path).relative_to(run.path)}`)"
                )
    if not failed:
        lines.append("none")
    lines += ["", "## Plots", ""]
    lines += [f"![{p.stem}]({p.relative_to(run.path)})" for p in plots]
    report_path = run.path / "report.md"
    report_path.write_text("\n".join(lines) + "\n")
    return report_path


def _success_bars(ax: Any, cfg: EvalConfig, rows: list[dict[str, Any]]) -> None:
    """Fig. 6 style on ``ax``: success rate bars per task and method (the first ablation), with
    their 95 % Wilson intervals."""
    width = 0.8 / max(1, len(cfg.methods))
    for j, method in enumerate(cfg.methods):
        xs, ys, err_lo, err_hi = [], [], [], []
        for i, task in enumerate(cfg.tasks):
            sel = [r for r in rows if r["task"] == task and r["method"] == method and r["ablation"] == cfg.ablations[0]]
            if sel:
                r = sel[0]
                xs.append(i + j * width)
                ys.append(r["success_rate"])
                err_lo.append(r["success_rate"] - r["wilson95"][0])
                err_hi.append(r["wilson95"][1] - r["success_rate"])
        ax.bar(xs, ys, width, yerr=[err_lo, err_hi], capsize=3, label=method)
    ax.set_xticks([i + width * (len(cfg.methods) - 1) / 2 for i in range(len(cfg.tasks))], cfg.tasks)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate")
    ax.legend(fontsize=7)
    ax.set_title("success per task and method (95 % Wilson)")


def _sensors_ratios(top: Any, bottom: Any, log: dict[str, Any], task: str) -> None:
    """Fig. 4 style, one trial's column: its sensor values (|f_c| [N], |d^n|, |d^f| [cm], the
    reward reading) on ``top`` and its blending ratios on ``bottom``, against policy time [s]."""
    pol, reward = log.get("policy"), log.get("reward")
    if pol is not None and len(pol["time_s"]):
        t = pol["time_s"] - pol["time_s"][0]
        s = pol["s_t"]
        top.plot(t, np.linalg.norm(s[:, 8:11], axis=1), label="|f_c| [N]")
        top.plot(t, 100 * np.linalg.norm(s[:, 16:19], axis=1), label="|d^n| [cm]")
        top.plot(t, 100 * np.linalg.norm(s[:, 13:16], axis=1), label="|d^f| [cm]", alpha=0.7)
        if reward is not None and len(reward["time_s"]):
            tr = reward["time_s"] - pol["time_s"][0]
            sel = tr >= 0
            top.plot(tr[sel], np.degrees(reward["value"][sel]) / 10 if task != "turn_breaker"
                     else 10 * reward["value"][sel], label="reward [10 deg]" if task != "turn_breaker"
                     else "breaker on [x10]")  # fmt: skip
        names = log["attrs"].get("primitives", [])
        ratios = pol["ratios"]
        if ratios.ndim == 2 and ratios.shape[1]:
            for c in range(ratios.shape[1]):
                bottom.plot(t, ratios[:, c], label=str(names[c]) if c < len(names) else f"r{c}")
    a = log["attrs"]
    top.set_title(f"trial {a['trial']}: {'success' if a['success'] else a['cause']}", fontsize=9)
    bottom.set_xlabel("policy time [s]")
    bottom.set_ylim(-0.05, 1.05)
    top.legend(fontsize=6)
    bottom.legend(fontsize=6)


def _accel_profile(axes: Any, log: dict[str, Any], policy_phase: int) -> None:
    """One trial's end-effector acceleration [m/s^2] over the policy phase on ``axes`` (x, y, z):
    finite differences of the measured velocity, low-passed at 10 Hz (none if too short)."""
    from pbhw.evaluation.metrics import lowpass

    robot = log.get("robot")
    if robot is None:
        return
    sel = robot["phase"] == policy_phase
    if sel.sum() < 3:
        return
    t = robot["time_s"][sel]
    dt = float(np.median(np.diff(t)))
    acc = lowpass(np.gradient(lowpass(robot["v_ee_m_s"][sel], dt, 10.0), dt, axis=0), dt, 10.0)
    for ax_i, axis in enumerate("xyz"):
        axes[ax_i].plot(t - t[0], acc[:, ax_i], label=f"trial {log['attrs']['trial']}")
        axes[ax_i].set_ylabel(f"a_{axis} [m/s²]")


def write_plots(run: RunDir, rows: list[dict[str, Any]], max_trials_plotted: int = 3) -> list[Path]:
    """The report's figures (PNG, matplotlib's Agg backend); returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = run.path / "plots"
    out.mkdir(exist_ok=True)
    paths: list[Path] = []
    cfg = run.config

    fig, ax = plt.subplots(figsize=(max(4.0, 1.6 * len(cfg.tasks) * max(1, len(cfg.methods)) / 2), 3.2))
    _success_bars(ax, cfg, rows)
    fig.tight_layout()
    paths.append(out / "success_bars.png")
    fig.savefig(paths[-1], dpi=100)
    plt.close(fig)

    policy_phase = PHASES.index("policy")
    for (task, method, ablation), trials in load_outcomes(run).items():
        name = f"{task}_{method}_{ablation_slug(ablation)}"
        logs = [read_trial(p) for _, p in trials[:max_trials_plotted]]
        # Fig. 4 style: sensor values against blending ratios, per trial.
        fig, axes = plt.subplots(2, len(logs), figsize=(4.0 * len(logs), 5.0), squeeze=False, sharex="col")
        for k, log in enumerate(logs):
            _sensors_ratios(axes[0][k], axes[1][k], log, task)
        axes[0][0].set_ylabel("sensor values")
        axes[1][0].set_ylabel("blending ratio")
        fig.suptitle(f"{task} / {method} / {ablation}: sensors vs blending ratios", fontsize=10)
        fig.tight_layout()
        paths.append(out / f"sensors_ratios_{name}.png")
        fig.savefig(paths[-1], dpi=90)
        plt.close(fig)

        # Acceleration profiles of the policy phase (finite differences of the measured velocity).
        fig, axes2 = plt.subplots(3, 1, figsize=(6.0, 5.0), sharex=True)
        for log in logs:
            _accel_profile(axes2, log, policy_phase)
        axes2[-1].set_xlabel("policy time [s]")
        axes2[0].legend(fontsize=6)
        fig.suptitle(f"{task} / {method} / {ablation}: end-effector acceleration", fontsize=10)
        fig.tight_layout()
        paths.append(out / f"accel_{name}.png")
        fig.savefig(paths[-1], dpi=90)
        plt.close(fig)
    return paths


def write_all(run: RunDir, plots: bool = True, wall_s: float | None = None) -> dict[str, Path]:
    """results.json, the plots and report.md; returns their paths by name."""
    results = write_results(run)
    rows = results_rows(run)
    plot_paths = write_plots(run, rows) if plots else []
    report = write_report(run, rows, plot_paths, wall_s)
    return {"results": results, "report": report, **{p.stem: p for p in plot_paths}}
