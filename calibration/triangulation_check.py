"""``pbhw calibrate triangulation``: the 3-D error of the sensing pipeline's triangulation with
calibrated camera parameters, over the workspace.

A small target (in sim: the green ball of :mod:`pbhw.sim.triangulation_target`, placed by the
procedure as an operator would) is moved through a grid of positions spread over the
workspace. At each, the robot points the finger camera at it from ``view_distance_m``
(approaching from above and from the robot's side, so that the arm never hides the target from
the fixed camera); one finger frame and the fixed frame exposed with it are taken at rest; the
target's centroid is found in both (colour threshold + image moments); and the pipeline's own
:class:`~pbhw.sensing.triangulation.TwoViewTriangulator`, loaded from the calibration directory exactly
as :class:`~pbhw.sensing.pipeline.SensingPipeline` loads it, gives its 3-D position. The error is the
distance to the target's true position. On the sim rig the same centroids are also
triangulated with the simulator's true camera parameters, which separates the error due to
the calibration from that of the centroids themselves.

The results go to ``triangulation_check.md`` (table and figures), ``triangulation_check.png``
(the error over the workspace, top and side views) and ``triangulation_check.json``.

The truth of a target's position comes from the simulator; on the bench this check needs a
surveyed target placement, which is not implemented yet: the command says so instead of
running.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import matplotlib
import numpy as np
from numpy.typing import NDArray
from rich.console import Console
from rich.table import Table as RichTable

from pbhw.calibration.arm_poser import ArmPoser
from pbhw.calibration.calibration_report import Table, write_report
from pbhw.calibration.camera_calibration_io import camera_file_path
from pbhw.calibration.camera_procedures import open_calibration_rig
from pbhw.errors import CalibrationError
from pbhw.rig import Rig
from pbhw.samples import FloatArray, ImageSample
from pbhw.sensing.triangulation import TwoViewTriangulator

matplotlib.use("Agg")
import matplotlib.pyplot as plt

MIN_TARGET_PIXELS = 4


@dataclass(frozen=True)
class TriangulationCheckOptions:
    """Options of the check.

    Attributes:
        calibration_dir: Folder with ``finger_camera.json`` and ``fixed_camera.json``.
        out: Where the table, plot and report go (default: ``calibration_dir``).
        rig: ``"sim"`` (bench: not yet, see the module docstring).
        seed: Seed of the target positions (and the sim rig).
        targets: Number of target positions measured (unreachable views are replaced).
        region_min_m, region_max_m: Corners of the workspace box the targets fill, base frame, [m].
        keep_clear_of_m: Targets keep this horizontal distance from the task object's mount, [m].
        view_distance_m: Fingertip distance from the target when the finger camera looks at it, [m].
        view_direction_base: Direction from the target to the finger camera (base frame).
    """

    calibration_dir: Path
    out: Path | None = None
    rig: str = "sim"
    seed: int = 0
    targets: int = 12
    region_min_m: tuple[float, float, float] = (0.35, -0.25, 0.05)
    region_max_m: tuple[float, float, float] = (0.65, 0.20, 0.30)
    keep_clear_of_m: float = 0.08
    view_distance_m: float = 0.15
    view_direction_base: tuple[float, float, float] = (-0.4, 0.35, 1.0)


@dataclass(frozen=True)
class TargetResult:
    """One target position.

    Attributes:
        truth_m: Where the target is (3,), [m].
        estimate_m: The triangulated position with the calibrated parameters (3,), NaN if none.
        error_mm: |estimate - truth| [mm] (NaN if not triangulated).
        accepted: Whether the triangulation passed its quality gates.
        reason: The first failed gate, or why there is no estimate.
        ray_angle_deg: Angle between the two viewing rays.
        reprojection_px: Larger reprojection error of the two views.
        error_true_params_mm: The same centroids triangulated with the true parameters (sim).
    """

    truth_m: tuple[float, float, float]
    estimate_m: tuple[float, float, float]
    error_mm: float
    accepted: bool
    reason: str
    ray_angle_deg: float
    reprojection_px: float
    error_true_params_mm: float = math.nan


@dataclass(frozen=True)
class TriangulationCheckRun:
    results: list[TargetResult]
    figures: dict[str, float]
    report_path: Path
    plot_path: Path
    json_path: Path


def target_positions(options: TriangulationCheckOptions, object_mount_m: FloatArray | None) -> list[FloatArray]:
    """``targets`` seeded positions stratified over the region (a Latin hypercube), away from
    the task object, in random order (so that any first part of them spreads over the region
    too)."""
    rng = np.random.default_rng(options.seed)
    lo, hi = np.asarray(options.region_min_m), np.asarray(options.region_max_m)
    out: list[FloatArray] = []
    tries = 0
    while len(out) < options.targets and tries < 50:
        tries += 1
        n = options.targets
        u = (np.array([rng.permutation(n) for _ in range(3)]).T + rng.uniform(0, 1, (n, 3))) / n
        for p in lo + u * (hi - lo):
            if object_mount_m is not None and np.hypot(*(p[:2] - object_mount_m[:2])) < options.keep_clear_of_m:
                continue
            out.append(p)
            if len(out) == options.targets:
                break
    return [out[i] for i in rng.permutation(len(out))]


def target_centroid_px(rgb: NDArray[np.uint8]) -> FloatArray | None:
    """Centroid (u, v) [px] of the green target in an RGB image, or None if not seen."""
    img = rgb.astype(np.int16)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    mask = ((g > 40) & (g > 2 * r) & (g > 2 * b)).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask)
    if n < 2:
        return None
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    if stats[k, cv2.CC_STAT_AREA] < MIN_TARGET_PIXELS:
        return None
    m = cv2.moments((labels == k).astype(np.uint8), binaryImage=True)
    return np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]])


def _look_at(p_target: FloatArray, direction: FloatArray, distance_m: float) -> FloatArray:
    d = direction / np.linalg.norm(direction)
    z = -d
    x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack((x, np.cross(z, x), z))
    T[:3, 3] = p_target + distance_m * d
    return T


def _fixed_frame_with(rig: Rig, poser: ArmPoser, finger: ImageSample) -> ImageSample:
    """The fixed camera's frame exposed with ``finger`` (within the pairing tolerance)."""
    tol = rig.config.sensing.match_tolerance_s
    for _ in range(200):
        frame = rig.fixed_camera.latest()
        if frame is not None and abs(frame.time - finger.time) <= tol:
            return frame
        if frame is not None and frame.time > finger.time + tol:
            break
        poser.hold_tick()
    raise CalibrationError("fixed_camera: no frame exposed with the finger camera's; check that both cameras stream")


def _triangulators(
    rig: Rig, calibration_dir: Path, truth_dir: Path | None
) -> tuple[TwoViewTriangulator, TwoViewTriangulator | None]:
    cfg = rig.config
    finger_size = (cfg.finger_camera.width_px, cfg.finger_camera.height_px)
    fixed_size = (cfg.fixed_camera.width_px, cfg.fixed_camera.height_px)
    calibrated = TwoViewTriangulator.from_files(
        camera_file_path(calibration_dir, "finger_camera"),
        camera_file_path(calibration_dir, "fixed_camera"),
        rig.kinematics,
        rig=cfg.kind,
        finger_size_px=finger_size,
        fixed_size_px=fixed_size,
    )
    if truth_dir is None:
        return calibrated, None
    truth = TwoViewTriangulator.from_files(
        camera_file_path(truth_dir, "finger_camera"),
        camera_file_path(truth_dir, "fixed_camera"),
        rig.kinematics,
        finger_size_px=finger_size,
        fixed_size_px=fixed_size,
    )
    return calibrated, truth


def run_triangulation_check(
    options: TriangulationCheckOptions, console: Console | None = None
) -> TriangulationCheckRun:
    """Run the check and write its table, plot and report."""
    console = console or Console()
    out = Path(options.out or options.calibration_dir)
    with contextlib.ExitStack() as stack:
        from pbhw.rig import resolve_config

        if resolve_config(options.rig).kind != "sim":
            raise CalibrationError(
                "pbhw calibrate triangulation needs targets at known positions: on the bench that is a surveyed "
                "target placement, not implemented yet; run it on the sim rig (--rig sim)"
            )
        from pbhw.sim.ground_truth import site_position_m
        from pbhw.sim.ground_truth_calibration import write_ground_truth_calibrations
        from pbhw.sim.triangulation_target import place_target, target_scene_extra

        rig = stack.enter_context(open_calibration_rig(options.rig, options.seed, target_scene_extra()))
        world = rig.world
        assert world is not None
        truth_dir = Path(stack.enter_context(tempfile.TemporaryDirectory()))
        write_ground_truth_calibrations(truth_dir, world.model, rig.config)
        calibrated, truth = _triangulators(rig, Path(options.calibration_dir), truth_dir)
        poser = ArmPoser(rig)
        direction = np.asarray(options.view_direction_base, dtype=float)
        # Three candidates per wanted target: views that are unreachable are skipped.
        candidates = dataclasses.replace(options, targets=3 * options.targets)
        positions = target_positions(candidates, site_position_m(world, world.task.target_site))
        poser.set_home(_look_at(positions[0], direction, options.view_distance_m))
        results: list[TargetResult] = []
        for i, p in enumerate(positions):
            if len(results) == options.targets:
                break
            place_target(world, p)
            planned = poser.plan(_look_at(p, direction, options.view_distance_m))
            if planned is None:
                console.print(
                    f"target {i:2d} at {np.round(p, 3)}: [yellow]unreachable view, skipped[/yellow]", highlight=False
                )
                continue
            poser.move_to(planned)
            finger = poser.capture(rig.finger_camera)
            fixed = _fixed_frame_with(rig, poser, finger.image)
            results.append(_measure(p, finger.image, finger.q_rad, fixed, calibrated, truth))
            r = results[-1]
            console.print(
                f"target {i:2d} at {np.round(p, 3)}: error {r.error_mm:6.2f} mm "
                f"({'accepted' if r.accepted else r.reason}); true parameters {r.error_true_params_mm:6.2f} mm",
                highlight=False,
            )
    if not any(math.isfinite(r.error_mm) for r in results):
        raise CalibrationError("triangulation check: the target was never triangulated; check both cameras see it")
    return _write_outputs(options, out, results, console)


def _measure(
    p_true: FloatArray,
    finger: ImageSample,
    q_rad: FloatArray,
    fixed: ImageSample,
    calibrated: TwoViewTriangulator,
    truth: TwoViewTriangulator | None,
) -> TargetResult:
    nan3 = (math.nan, math.nan, math.nan)
    truth_t = (float(p_true[0]), float(p_true[1]), float(p_true[2]))
    uv_a = target_centroid_px(np.asarray(finger.rgb))
    uv_b = target_centroid_px(np.asarray(fixed.rgb))
    if uv_a is None or uv_b is None:
        which = "finger" if uv_a is None else "fixed"
        return TargetResult(truth_t, nan3, math.nan, False, f"not seen by the {which} camera", math.nan, math.nan)
    res = calibrated.triangulate(uv_a, q_rad, uv_b, time_s=finger.time)
    err = float(np.linalg.norm(res.p_base_m - p_true)) * 1e3
    err_true = math.nan
    if truth is not None:
        ref = truth.triangulate(uv_a, q_rad, uv_b)
        err_true = float(np.linalg.norm(ref.p_base_m - p_true)) * 1e3
    est = res.p_base_m
    return TargetResult(
        truth_t,
        (float(est[0]), float(est[1]), float(est[2])),
        err,
        bool(res.accepted),
        str(res.reason),
        float(res.ray_angle_deg),
        float(res.max_reprojection_px),
        err_true,
    )


def _figures(results: list[TargetResult]) -> dict[str, float]:
    err = np.array([r.error_mm for r in results if math.isfinite(r.error_mm)])
    ref = np.array([r.error_true_params_mm for r in results if math.isfinite(r.error_true_params_mm)])
    return {
        "targets": float(len(results)),
        "triangulated": float(err.size),
        "accepted": float(sum(r.accepted for r in results)),
        "median_error_mm": float(np.median(err)) if err.size else math.nan,
        "p90_error_mm": float(np.percentile(err, 90)) if err.size else math.nan,
        "max_error_mm": float(err.max()) if err.size else math.nan,
        "median_error_true_params_mm": float(np.median(ref)) if ref.size else math.nan,
    }


def _plot(path: Path, results: list[TargetResult]) -> Path:
    ok = [r for r in results if math.isfinite(r.error_mm)]
    P = np.array([r.truth_m for r in ok]).reshape(-1, 3)
    e = np.array([r.error_mm for r in ok])
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, (i, j, label) in zip(axes, ((0, 1, "top view: y [m]"), (0, 2, "side view: z [m]")), strict=True):
        sc = ax.scatter(P[:, i], P[:, j], c=e, cmap="viridis", s=60, vmin=0.0)
        for p, err in zip(P, e, strict=True):
            ax.annotate(f"{err:.1f}", (p[i], p[j]), textcoords="offset points", xytext=(4, 4), fontsize=7)
        ax.set_xlabel("x [m] (base frame)")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    fig.colorbar(sc, ax=axes, label="triangulation error [mm]")
    fig.suptitle("Triangulation error over the workspace, calibrated parameters")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _write_outputs(
    options: TriangulationCheckOptions, out: Path, results: list[TargetResult], console: Console
) -> TriangulationCheckRun:
    out.mkdir(parents=True, exist_ok=True)
    figures = _figures(results)
    plot = _plot(out / "triangulation_check.png", results)
    rows = [
        (
            str(i),
            ", ".join(f"{c:.3f}" for c in r.truth_m),
            f"{r.error_mm:.2f}",
            "yes" if r.accepted else r.reason,
            f"{r.ray_angle_deg:.1f}",
            f"{r.reprojection_px:.2f}",
            f"{r.error_true_params_mm:.2f}",
        )
        for i, r in enumerate(results)
    ]
    header = ("#", "target [m]", "error [mm]", "accepted", "ray angle [deg]", "reproj. [px]", "true params [mm]")
    report = write_report(
        out / "triangulation_check.md",
        "pbhw calibrate triangulation",
        {"calibration_dir": str(options.calibration_dir), "rig": options.rig, "seed": options.seed, **figures},
        [Table("Targets", header, rows)],
        [plot],
    )
    json_path = out / "triangulation_check.json"
    json_path.write_text(json.dumps({"figures": figures, "targets": [asdict(r) for r in results]}, indent=2) + "\n")
    table = RichTable(title="triangulation check (calibrated parameters)")
    for h in header:
        table.add_column(h)
    for row in rows:
        table.add_row(*row)
    console.print(table)
    console.print(
        f"median error {figures['median_error_mm']:.2f} mm "
        f"(true parameters {figures['median_error_true_params_mm']:.2f} mm), "
        f"max {figures['max_error_mm']:.2f} mm; wrote {report}, {plot}, {json_path}",
        highlight=False,
    )
    return TriangulationCheckRun(results, figures, report, plot, json_path)
