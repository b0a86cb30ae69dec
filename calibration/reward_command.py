"""``pbhw calibrate reward``: the reward-sensor maps (procedure: :mod:`pbhw.calibration.reward_maps`).

On the sim rig (default) each task object's joint is held at the reference angles and read
through the wire-level board mock and the serial driver; the maps are then checked against the
sim joints at random angles. With ``--port`` the board on that serial port is read and the
operator sets each reference. Writes ``board.json`` (the board's ``reward_sensors`` calibration
file), ``reward_fits.png`` and ``reward_report.md`` into ``--out``.
"""

from __future__ import annotations

import argparse
import contextlib
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from pbhw.calibration.calibration_file import write_calibration
from pbhw.calibration.reward_maps import (
    ANGLE_SENSORS,
    SENSOR_RANGE_RAD,
    CountsSource,
    ReferenceSetter,
    RewardCalibrationResult,
    RewardPlan,
    calibrate_reward_sensors,
)

DEVICE = "board"
FILE_NAME = "board.json"
"""The board's calibration file in the output folder (``<device>.json``, as the cameras')."""


def add_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``reward`` under ``pbhw calibrate``."""
    p = subparsers.add_parser(
        "reward",
        help="reward-sensor maps: flex counts -> cap angle, pot counts -> dial angle, breaker volts -> state",
        description="Hold each reward sensor's object at reference angles (sim: its joint; bench: the operator, "
        "prompted), fit monotonic counts->angle polynomials and the breaker's hysteresis thresholds, and write the "
        "board's calibration file (board.json), a plot and reward_report.md into --out.",
    )
    p.add_argument("--out", type=Path, default=Path("out/calibration"), help="output folder (default out/calibration)")
    p.add_argument("--seed", type=int, default=0, help="sim seed (default 0)")
    p.add_argument("--port", default=None, help="bench: the board's serial port (default: the sim rig)")
    p.add_argument("--rig", default=None, help="rig name stamped in the file (default: sim, or bench with --port)")
    p.add_argument("--references", type=int, default=12, help="reference angles per angle sensor (default 12)")
    p.add_argument("--samples", type=int, default=8, help="samples averaged per reference (default 8)")
    p.add_argument("--max-degree", type=int, default=5, help="highest polynomial degree tried (default 5)")
    p.add_argument("--check-angles", type=int, default=15, help="sim: random angles checked per sensor (default 15)")
    p.set_defaults(func=run)


@contextlib.contextmanager
def _bench_session(port: str) -> Iterator[object]:
    from pbhw.calibration.reward_readings import BoardCounts, OperatorReference
    from pbhw.drivers.sensor_board_serial import SerialSensorBoard

    board = SerialSensorBoard(port, sample_rate_Hz=200)
    board.connect()
    try:
        source, setter = BoardCounts(board), OperatorReference()

        @contextlib.contextmanager
        def session(_sensor: str) -> Iterator[tuple[CountsSource, ReferenceSetter]]:
            yield source, setter

        yield session
    finally:
        board.close()


@contextlib.contextmanager
def _sim_session(seed: int) -> Iterator[object]:
    from pbhw.sim.reward_references import sim_reward_session

    @contextlib.contextmanager
    def session(sensor: str) -> Iterator[tuple[CountsSource, ReferenceSetter]]:
        with sim_reward_session(sensor, seed) as (source, setter, _board):
            yield source, setter

    yield session


def plot_fits(result: RewardCalibrationResult, path: Path) -> Path:
    """Counts -> angle fits with their references, and the residuals (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(result.fits), figsize=(5 * len(result.fits), 6), squeeze=False)
    for col, (sensor, fit) in enumerate(result.fits.items()):
        counts = np.array([r.counts for r in fit.readings])
        angles = np.degrees([r.angle_rad for r in fit.readings])
        grid = np.linspace(*fit.poly.counts_range, 200)
        axes[0, col].plot(grid, np.degrees([fit.poly(c) for c in grid]), label=f"degree {fit.degree} fit")
        axes[0, col].plot(counts, angles, "o", label="references")
        axes[0, col].set(title=sensor, xlabel="raw counts", ylabel="angle [deg]")
        axes[0, col].legend()
        resid = np.degrees([fit.poly(c) for c in counts]) - angles
        axes[1, col].axhline(0.0, color="grey", lw=0.5)
        axes[1, col].plot(angles, resid, "o-")
        axes[1, col].set(xlabel="reference angle [deg]", ylabel="fit - reference [deg]")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _report(result: RewardCalibrationResult, file: Path, checks: dict[str, float] | None) -> str:
    lines = ["# Reward-sensor calibration", "", f"Calibration file: `{file.name}`", ""]
    lines += [
        "| sensor | degree | references | max residual [deg] | leave-one-out max [deg] |",
        "|---|---|---|---|---|",
    ]
    for sensor, f in result.fits.items():
        lines.append(
            f"| {sensor} | {f.degree} | {len(f.readings)} | {math.degrees(f.max_residual_rad):.3f} | "
            f"{math.degrees(f.loo_max_error_rad):.3f} |"
        )
    b = result.breaker
    lines += [
        "",
        f"Breaker: off {b.off_level_V:.3f} V, on {b.on_level_V:.3f} V, noise {b.noise_V:.4f} V; thresholds "
        f"off < {b.calibration.off_threshold_V:.3f} V, on > {b.calibration.on_threshold_V:.3f} V "
        f"(band {b.band_V:.3f} V), debounce {b.calibration.debounce_samples} samples.",
    ]
    if checks:
        lines += ["", "Check against the sim joints (random angles, read back through the board link with this file):"]
        lines += [f"- {k}: {v:.3f}" for k, v in checks.items()]
    lines += ["", "![fits](reward_fits.png)", ""]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run the calibration; 0 on success (and, in sim, every checked angle within 1 deg)."""
    from rich.console import Console
    from rich.table import Table

    console = Console()
    references = {s: tuple(float(a) for a in np.linspace(*SENSOR_RANGE_RAD[s], args.references)) for s in ANGLE_SENSORS}
    plan = RewardPlan(references_rad=references, samples_per_reference=args.samples, max_degree=args.max_degree)
    bench = args.port is not None
    rig = args.rig or ("bench" if bench else "sim")
    opener = _bench_session(args.port) if bench else _sim_session(args.seed)
    console.print(f"[bold]pbhw calibrate reward[/] on the {rig} rig" + (f" (port {args.port})" if bench else ""))
    with opener as session:
        result = calibrate_reward_sensors(session, plan, feedback=console.print)  # type: ignore[arg-type]
    out: Path = args.out
    path = write_calibration(out / FILE_NAME, result.to_file(DEVICE, rig))
    plot_fits(result, out / "reward_fits.png")
    checks: dict[str, float] | None = None
    ok = True
    if not bench:
        from pbhw.drivers.board_calibration import load_reward_calibration
        from pbhw.sim.reward_references import check_recovered_angles

        pairs = check_recovered_angles(load_reward_calibration(path, DEVICE, rig), args.check_angles, args.seed + 1)
        checks = {}
        for sensor, pp in pairs.items():
            err = np.degrees([abs(reading - truth) for truth, reading in pp])
            checks[f"{sensor}_recovered_max_error_deg"] = float(err.max())
            checks[f"{sensor}_recovered_median_error_deg"] = float(np.median(err))
        ok = all(v <= 1.0 for k, v in checks.items() if k.endswith("max_error_deg"))
    (out / "reward_report.md").write_text(_report(result, path, checks))
    table = Table(title="reward-sensor calibration")
    for col in ("figure", "value"):
        table.add_column(col)
    for k, v in {**result.quality(), **(checks or {})}.items():
        table.add_row(k, f"{v:.4f}" if isinstance(v, float) else str(v))
    console.print(table)
    console.print(f"wrote {path}, {out / 'reward_fits.png'}, {out / 'reward_report.md'}")
    return 0 if ok else 1
