"""``pbhw calibrate led``: the finger LED's proximity threshold (collection:
:mod:`pbhw.calibration.led_stations`; choice and file: :mod:`pbhw.calibration.led_threshold`).

On the sim rig (default) the scripted robot holds the finger over the table at each station;
on a bench rig (``--rig bench.toml``) the robot does the same over a surface of known height
(``--surface-z-m``), or the operator holds a target (``--stage operator``). Writes
``finger_camera_led.json`` (the calibration file the sensing pipeline loads from its
calibration folder), ``led_scores.png`` (the score distributions) and ``led_report.md`` into ``--out``.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from pbhw.calibration.calibration_file import write_calibration
from pbhw.calibration.led_threshold import LedCalibrationResult
from pbhw.calibration.led_threshold_file import FILE_NAME

DEFAULT_SPOT_XY_M = (0.35, -0.25)
"""A spot on the sim table clear of every task object [m]."""


def add_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``led`` under ``pbhw calibrate``."""
    p = subparsers.add_parser(
        "led",
        help="finger-LED proximity threshold from score distributions at known distances",
        description="Lock the finger camera's exposure, gain and white balance, blink the LED with nothing near "
        "(noise floor) and with a flat surface at known distances from the skin, choose the threshold that separates "
        "near (<= 1 cm) from far (>= 2 cm) pixels, check it on held-out stations, and write finger_camera_led.json, "
        "led_scores.png and led_report.md into --out.",
    )
    p.add_argument("--out", type=Path, default=Path("out/calibration"), help="output folder (default out/calibration)")
    p.add_argument("--rig", default="sim", help="sim (default), or a bench rig config file")
    p.add_argument("--task", default=None, help="sim task scene (default: from the config)")
    p.add_argument("--seed", type=int, default=None, help="sim seed (default: from the config)")
    p.add_argument("--stage", choices=("robot", "operator"), default="robot",
                   help="robot: the arm holds the finger over a flat surface; operator: a target in hand")  # fmt: skip
    p.add_argument("--surface-z-m", type=float, default=None, help="height of the surface [m] (sim: the table)")
    p.add_argument("--spot", type=float, nargs=2, default=DEFAULT_SPOT_XY_M, metavar=("X_M", "Y_M"),
                   help="spot on the surface [m] (default 0.35 -0.25, clear of the sim task objects)")  # fmt: skip
    p.add_argument("--hold-s", type=float, default=0.4, help="time frames are taken at each station [s]")
    p.add_argument("--exposure-s", type=float, default=None, help="exposure to lock [s] (default: the camera's)")
    p.add_argument("--gain", type=float, default=None, help="analogue gain to lock (default: the camera's)")
    p.add_argument("--white-balance-k", type=float, default=None, help="white balance to lock [K] (default: camera's)")
    p.add_argument("--min-accuracy", type=float, default=0.99, help="pixel accuracy required (default 0.99)")
    p.set_defaults(func=run)


def plot_scores(result: LedCalibrationResult, path: Path) -> Path:
    """Pixel-score histograms per station with the threshold and its margin, and the median
    score against distance (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, margin = result.threshold.threshold, result.threshold.margin
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13, 4.8))
    lo = min((s.p_low for s in result.stations if math.isfinite(s.p_low)), default=-0.05)
    hi = max((s.p_high for s in result.stations if math.isfinite(s.p_high)), default=1.0)
    bins = np.linspace(lo - 0.01, hi + 0.01, 200)
    for summary, scores in zip(result.stations, result.scores, strict=True):
        if not scores:
            continue
        flat = np.concatenate([s.ravel() for s in scores])
        style = "-" if summary.purpose == "calibration" else "--"
        ax.hist(flat, bins=bins, histtype="step", linestyle=style, label=f"{summary.name} ({summary.purpose[:3]})")
    ax.axvline(t, color="k", lw=1.5, label=f"threshold {t:.4f}")
    if margin > 0:
        ax.axvspan(t - margin, t + margin, color="grey", alpha=0.2, label=f"margin +-{margin:.4f}")
    ax.set(yscale="log", xlabel="proximity score (units of gain_counts)", ylabel="pixels",
           title="pixel scores per station (LED-on vs off neighbours)")  # fmt: skip
    ax.legend(fontsize=7)
    near = [s for s in result.stations if math.isfinite(s.distance_m) and s.on_frames]
    d = np.array([s.measured_m for s in near]) * 1e3
    med = np.array([s.median for s in near])
    err = np.array([[s.median - s.p_low for s in near], [s.p_high - s.median for s in near]])
    bx.errorbar(d, med, yerr=err, fmt="o", capsize=3, label="median, 0.1-99.9 %")
    bx.axhline(t, color="k", lw=1.5, label="threshold")
    for x in (result.threshold.near_max_m * 1e3, result.threshold.far_min_m * 1e3):
        bx.axvline(x, color="grey", ls=":")
    bx.set(xlabel="surface distance from the skin [mm]", ylabel="score", title="score against distance")
    bx.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _report(result: LedCalibrationResult, rig: str) -> str:
    th, c = result.threshold, result.choice
    e = th.exposure
    lines = [
        "# LED threshold calibration",
        "",
        f"Rig `{rig}`; camera locked at exposure {e.exposure_s * 1e3:.2f} ms, gain {e.gain:g}, white balance "
        f"{e.white_balance_K:g} K; {th.width_px}x{th.height_px} px; score blur {th.blur_px} px, gain_counts "
        f"{th.gain_counts:g}.",
        "",
        f"**Threshold {th.threshold:.4f}** ({th.threshold * th.gain_counts:.2f} counts), **margin {th.margin:.4f}** "
        f"({th.margin * th.gain_counts:.2f} counts, {c.margin_sigmas:.1f} noise sigmas; noise std {c.noise_std:.4f}).",
        f"Calibration pixels labelled right: near {100 * c.near_accuracy:.3f} % of {c.n_near}, far "
        f"{100 * c.far_accuracy:.3f} % of {c.n_far}. Held-out stations: near "
        f"{100 * result.validation_near_accuracy:.3f} %, far {100 * result.validation_far_accuracy:.3f} %.",
        "",
        "| station | purpose | measured [mm] | on frames | median | 0.1 % | 99.9 % | correct | correct at 0.05 |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for s in result.stations:
        measured = f"{s.measured_m * 1e3:.2f}" if math.isfinite(s.measured_m) else "-"
        lines.append(
            f"| {s.name} | {s.purpose} | {measured} | {s.on_frames} | {s.median:.4f} | {s.p_low:.4f} | "
            f"{s.p_high:.4f} | {100 * s.correct:.2f} % | {100 * s.correct_default:.2f} % |"
        )
    lines += ["", "![scores](led_scores.png)", ""]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run the calibration; 0 when the held-out stations are labelled with --min-accuracy."""
    import dataclasses

    from rich.console import Console
    from rich.table import Table

    from pbhw.calibration.led_stations import (
        OperatorStage,
        RobotStage,
        StationPlan,
        TargetStage,
        collect_stations,
        sim_start_over_spot,
        sim_surface_z_m,
        surface_floor_config,
    )
    from pbhw.calibration.led_threshold import calibrate_led_threshold
    from pbhw.errors import CalibrationError
    from pbhw.interfaces import LedPattern
    from pbhw.rig import open_rig, resolve_config

    console = Console()
    config = resolve_config(args.rig, task=args.task, seed=args.seed)
    surface_z = args.surface_z_m
    if args.stage == "robot":
        if surface_z is None and config.kind != "sim":
            raise CalibrationError("--surface-z-m is required for the robot stage on the bench (the surface height)")
        config = surface_floor_config(config, 0.0 if surface_z is None else surface_z)
    plan = StationPlan(hold_s=args.hold_s)
    console.print(f"[bold]pbhw calibrate led[/] on the {config.kind} rig, {args.stage} stage")
    with open_rig(config=config) as rig:
        stage: TargetStage
        if args.stage == "robot":
            if surface_z is None:
                surface_z = sim_surface_z_m(rig)
            if rig.world is not None:
                sim_start_over_spot(rig, args.spot, 0.10, surface_z)
            stage = RobotStage(rig, surface_z, args.spot)
        else:
            stage = OperatorStage(rig.clock.now)
        current = rig.finger_camera.exposure()
        exposure = dataclasses.replace(
            current,
            exposure_s=args.exposure_s or current.exposure_s,
            gain=args.gain or current.gain,
            white_balance_K=args.white_balance_k or current.white_balance_K,
        )
        b = config.board
        pattern = LedPattern(period_s=b.led_period_s, duty=b.led_duty, pseudo_random=b.led_pseudo_random)
        run_ = collect_stations(rig.finger_camera, rig.board, stage, plan, pattern, exposure, console.print)
    cam = config.finger_camera
    result = calibrate_led_threshold(
        run_.stations, run_.labels, run_.exposure, width_px=cam.width_px, height_px=cam.height_px,
        min_accuracy=args.min_accuracy,
    )  # fmt: skip
    out: Path = args.out
    path = write_calibration(out / FILE_NAME, result.to_file(config.kind, {"led_edges": run_.edges}))
    plot_scores(result, out / "led_scores.png")
    (out / "led_report.md").write_text(_report(result, config.kind))
    table = Table(title=f"LED threshold {result.threshold.threshold:.4f}, margin {result.threshold.margin:.4f}")
    for col in ("station", "purpose", "on frames", "median score", "correct", "correct at 0.05"):
        table.add_column(col)
    for s in result.stations:
        table.add_row(s.name, s.purpose, str(s.on_frames), f"{s.median:.4f}", f"{100 * s.correct:.2f} %",
                      f"{100 * s.correct_default:.2f} %")  # fmt: skip
    console.print(table)
    for k, v in result.quality().items():
        console.print(f"  {k:<28} {v:.5f}")
    console.print(f"wrote {path}, {out / 'led_scores.png'}, {out / 'led_report.md'}")
    ok = all(math.isnan(a) or a >= args.min_accuracy for a in (result.validation_near_accuracy,
                                                                 result.validation_far_accuracy))  # fmt: skip
    return 0 if ok else 1
