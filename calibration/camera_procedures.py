"""The camera calibration procedures behind ``pbhw calibrate intrinsics|handeye|fixed``.

One procedure per camera, the same code on the sim and the bench rig:

* **finger camera** (eye-in-hand): the table board (:data:`TABLE_BOARD`) lies still; the robot
  moves the camera over it (:func:`camera_over_board_poses`);
* **fixed camera** (eye-to-hand): the finger board (:data:`FINGER_BOARD`) is carried on the
  finger; the robot presents it to the camera (:func:`board_before_camera_poses`).

Each run: generate the poses (seeded) and refuse a set whose rotations are about one axis;
collect views with live feedback until count and coverage suffice; fit the intrinsics with
``cv2.calibrateCamera`` (per-view errors, outlier views rejected and reported); solve the
hand-eye problem with every OpenCV method and keep the most consistent; bundle-adjust it with
the intrinsics (the robot's metric motion pins the focal length); write the calibration file
(:mod:`pbhw.calibration.camera_calibration_io`), the views it came from, and a report.

On the sim rig the board is put into the scene (:mod:`pbhw.sim.charuco_target`); on the bench it
is the printed board, placed as the plan's defaults say or as the options give.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console

from pbhw.calibration.arm_poser import ArmPoser
from pbhw.calibration.calibration_file import CameraCalibration
from pbhw.calibration.calibration_poses import (
    MIN_AXIS_SPREAD_DEG,
    BeforeCameraPlan,
    OverBoardPlan,
    board_before_camera_poses,
    camera_over_board_poses,
    require_rotation_diversity,
)
from pbhw.calibration.calibration_report import Table, plot_per_view_errors, write_report
from pbhw.calibration.camera_calibration_io import (
    intrinsics_file_path,
    load_intrinsics_file,
    save_views,
    write_camera_file,
    write_intrinsics_file,
)
from pbhw.calibration.charuco_board import FINGER_BOARD, TABLE_BOARD, CharucoBoardSpec
from pbhw.calibration.hand_eye import HandEyeResult, solve_hand_eye
from pbhw.calibration.intrinsics import IntrinsicsResult, board_poses, calibrate_intrinsics
from pbhw.calibration.view_collection import BoardView, CollectionCriteria, ConsoleFeedback, collect_views
from pbhw.errors import CalibrationError
from pbhw.interfaces import RgbCamera
from pbhw.rig import Rig, open_rig, resolve_config
from pbhw.samples import CameraIntrinsics, FloatArray


@dataclass(frozen=True)
class CameraSetup:
    """How one camera is calibrated.

    Attributes:
        device: The rig's device name.
        board: The board used.
        board_placement: Where the sim puts it (a :mod:`pbhw.sim.charuco_target` placement).
        eye_in_hand: True: camera on the flange, board still; False: camera still, board on the flange.
    """

    device: str
    board: CharucoBoardSpec
    board_placement: str
    eye_in_hand: bool

    @property
    def mount(self) -> str:
        return "flange" if self.eye_in_hand else "base"


CAMERAS: dict[str, CameraSetup] = {
    "finger": CameraSetup("finger_camera", TABLE_BOARD, "table", eye_in_hand=True),
    "fixed": CameraSetup("fixed_camera", FINGER_BOARD, "finger", eye_in_hand=False),
}


def camera_setup(camera: str) -> CameraSetup:
    try:
        return CAMERAS[camera]
    except KeyError:
        raise CalibrationError(f"unknown camera {camera!r}; valid cameras: {list(CAMERAS)}") from None


@dataclass(frozen=True)
class ProcedureOptions:
    """Options of a camera calibration run.

    Attributes:
        out: Output folder (the calibration directory the sensing pipeline reads).
        rig: ``"sim"``, ``"bench"`` or a rig config file.
        seed: Seed of the pose generation (and of the sim rig).
        views: Views needed.
        poses: Poses generated (some may be unreachable or miss the board); 0: 2.2 x views.
        min_coverage: Image coverage needed, in [0, 1].
        over_board: Where the table board is (finger camera).
        before_camera: Where the board is presented to the fixed camera.
        intrinsics_file: Start from these intrinsics instead of fitting them to the views.
        refine_intrinsics: Refine the intrinsics jointly with the hand-eye transform.
    """

    out: Path
    rig: str = "sim"
    seed: int = 0
    views: int = 12
    poses: int = 0
    min_coverage: float = 0.75
    over_board: OverBoardPlan = field(default_factory=OverBoardPlan)
    before_camera: BeforeCameraPlan = field(default_factory=BeforeCameraPlan)
    intrinsics_file: Path | None = None
    refine_intrinsics: bool = True


@dataclass(frozen=True)
class CameraViewsCalibration:
    """What a set of views gave.

    Attributes:
        views: The views collected.
        intrinsics_fit: The calibrateCamera fit (None when started from a file).
        hand_eye: The hand-eye (eye-in-hand or eye-to-hand) solution with its refined intrinsics.
    """

    views: list[BoardView]
    intrinsics_fit: IntrinsicsResult | None
    hand_eye: HandEyeResult

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self.hand_eye.intrinsics


def open_calibration_rig(rig: str, seed: int, *scene_additions: Any) -> Rig:
    """The rig for a calibration run; on the sim rig the given scene extras (board, target)
    are added to its scene."""
    config = resolve_config(rig, seed=seed)
    if config.kind != "sim":
        return open_rig(config=config)
    from pbhw.sim.scene import scene_extras

    with scene_extras(*scene_additions):
        return open_rig(config=config)


def _board_extra(setup: CameraSetup) -> Any:
    from pbhw.sim.charuco_target import board_scene_extra

    return board_scene_extra(setup.board_placement)


def generate_poses(setup: CameraSetup, options: ProcedureOptions) -> list[FloatArray]:
    """The seeded end-effector poses of a run; CalibrationError if their rotations are about
    one axis."""
    n = options.poses or round(2.2 * options.views)
    rng = np.random.default_rng(options.seed)
    if setup.eye_in_hand:
        poses = camera_over_board_poses(options.over_board, n, rng)
    else:
        poses = board_before_camera_poses(options.before_camera, n, rng)
    require_rotation_diversity([T[:3, :3] for T in poses], f"{setup.device} pose generation")
    return poses


def _camera_of(rig: Rig, setup: CameraSetup) -> RgbCamera:
    return rig.finger_camera if setup.eye_in_hand else rig.fixed_camera


def collect_camera_views(rig: Rig, setup: CameraSetup, options: ProcedureOptions, console: Console) -> list[BoardView]:
    """Move through the run's poses on the connected ``rig`` and collect the views."""
    poses = generate_poses(setup, options)
    poser = ArmPoser(rig)
    poser.set_home(poses[0])
    criteria = CollectionCriteria(
        min_views=options.views, min_coverage=options.min_coverage, min_axis_spread_deg=MIN_AXIS_SPREAD_DEG
    )
    console.print(
        f"[bold]{setup.device}[/bold]: collecting {options.views} views of the {setup.board.squares_x}x"
        f"{setup.board.squares_y} board ({len(poses)} poses planned)",
        highlight=False,
    )
    return collect_views(
        poser, _camera_of(rig, setup), setup.board, poses, criteria, ConsoleFeedback(console, options.views)
    )


def calibrate_camera_views(
    setup: CameraSetup,
    views: list[BoardView],
    width_px: int,
    height_px: int,
    *,
    initial: CameraIntrinsics | None = None,
    refine_intrinsics: bool = True,
) -> CameraViewsCalibration:
    """Intrinsics (unless ``initial`` is given) and the hand-eye solution from ``views``;
    outlier views of the intrinsics fit are left out of the hand-eye solution too."""
    fit = None
    used = views
    if initial is None:
        fit = calibrate_intrinsics(views, width_px, height_px)
        initial = fit.intrinsics
        used = [v for v in views if v.index in fit.per_view_rms_px]
    he = solve_hand_eye(
        used, board_poses(used, initial), initial, eye_in_hand=setup.eye_in_hand, refine_intrinsics=refine_intrinsics
    )
    return CameraViewsCalibration(views, fit, he)


def _source(setup: CameraSetup, options: ProcedureOptions, views_path: Path, n_views: int) -> dict[str, Any]:
    b = setup.board
    return {
        "procedure": "eye_in_hand" if setup.eye_in_hand else "eye_to_hand",
        "board": {
            "squares": [b.squares_x, b.squares_y],
            "square_m": b.square_m,
            "marker_m": b.marker_m,
            "dictionary": b.dictionary,
            "first_marker_id": b.first_marker_id,
        },
        "views": n_views,
        "views_data": views_path.name,
        "pose_seed": options.seed,
    }


def _intrinsics_figures(result: CameraViewsCalibration) -> dict[str, Any]:
    """The intrinsics' figures of a run, as its report's summary and an intrinsics file's
    ``quality`` both give them (``views_rejected`` a count: the per-view errors are
    ``rejected_rms_px`` in the file and a table in the report)."""
    k = result.intrinsics
    figures: dict[str, Any] = {
        "fx_px": float(k.K[0, 0]),
        "fy_px": float(k.K[1, 1]),
        "cx_px": float(k.K[0, 2]),
        "cy_px": float(k.K[1, 2]),
        "k1": float(k.dist[0]),
        "k2": float(k.dist[1]),
        "rms_reprojection_px": result.hand_eye.rms_reprojection_px,
    }
    if result.intrinsics_fit is not None:
        fit = result.intrinsics_fit
        figures["calibrateCamera_rms_px"] = fit.rms_px
        fit_quality = fit.quality()
        figures["views_used"] = fit_quality["views_used"]
        figures["views_rejected"] = fit_quality["views_rejected"]
    return figures


def calibration_quality(result: CameraViewsCalibration, *, intrinsics_only: bool) -> dict[str, Any]:
    """The ``quality`` a run writes into its calibration file: an intrinsics file's is the
    report's figures plus the fit's per-view errors; a full file's holds the hand-eye figures
    and the intrinsics fit's under ``intrinsics``."""
    he = result.hand_eye
    fit = result.intrinsics_fit
    if intrinsics_only:
        quality = _intrinsics_figures(result)
        if fit is not None:
            quality.update(fit.quality())
        quality["rms_reprojection_px"] = he.rms_reprojection_px
        return quality
    quality = {"rms_reprojection_px": he.rms_reprojection_px, "hand_eye": he.quality()}
    if fit is not None:
        quality["intrinsics"] = fit.quality()
    return quality


def write_procedure_report(
    options: ProcedureOptions, setup: CameraSetup, name: str, result: CameraViewsCalibration, extra: dict[str, Any]
) -> Path:
    """Write ``<device>_<name>_report.md`` (summary, per-view table and plot, hand-eye methods)
    into ``options.out``; ``extra`` adds summary figures."""
    out = Path(options.out)
    plots: list[Path] = []
    tables: list[Table] = []
    fit = result.intrinsics_fit
    if fit is not None:
        plots.append(
            plot_per_view_errors(
                out / f"{setup.device}_{name}_views.png", fit.per_view_rms_px, fit.rejected_rms_px, setup.device
            )
        )
        rows = [(str(i), f"{e:.3f}", "used") for i, e in sorted(fit.per_view_rms_px.items())]
        rows += [(str(i), f"{e:.3f}", "rejected (outlier)") for i, e in sorted(fit.rejected_rms_px.items())]
        tables.append(
            Table("Views (calibrateCamera)", ("view", "RMS [px]", "status"), sorted(rows, key=lambda r: int(r[0])))
        )
    he = result.hand_eye
    tables.append(
        Table(
            "Hand-eye methods (consistency of the still transform over the views)",
            ("method", "translation RMS [mm]", "rotation RMS [deg]"),
            [(n, f"{m.spread_mm:.3f}", f"{m.spread_deg:.3f}") for n, m in he.methods.items()],
        )
    )
    summary = {"rig": options.rig, "seed": options.seed, **_intrinsics_figures(result), **extra}
    return write_report(
        out / f"{setup.device}_{name}_report.md", f"pbhw calibrate {name}: {setup.device}", summary, tables, plots
    )


@dataclass(frozen=True)
class ProcedureRun:
    """A finished run: what it computed and where it wrote it.

    Attributes:
        result: The calibration.
        calibration_path: The file written.
        report_path: Its report.
        sim_truth_errors: On the sim rig, its errors against the simulator's true camera
            (``fx_err_pct``, ``fy_err_pct``, ``principal_point_err_px``, ``mount_err_mm``,
            ``mount_err_deg``); empty on the bench.
    """

    result: CameraViewsCalibration
    calibration_path: Path
    report_path: Path
    sim_truth_errors: dict[str, float] = field(default_factory=dict)


def sim_truth_errors(rig: Rig, setup: CameraSetup, result: CameraViewsCalibration) -> dict[str, float]:
    """The calibration's errors against the sim's true camera (empty on the bench): a
    diagnostic for the report only; nothing in the procedure uses the truth."""
    if rig.world is None:
        return {}
    import pinocchio as pin

    from pbhw.sim.ground_truth_calibration import SIM_CAMERAS, ground_truth_camera

    spec = next(c for c in SIM_CAMERAS if c.device == setup.device)
    k = result.intrinsics
    true = ground_truth_camera(rig.world.model, spec, k.width_px, k.height_px)
    K, K_true = k.K, true.intrinsics.K
    T, T_true = result.hand_eye.T, true.T_mount_optical
    return {
        "fx_err_pct": 100.0 * float(K[0, 0] / K_true[0, 0] - 1.0),
        "fy_err_pct": 100.0 * float(K[1, 1] / K_true[1, 1] - 1.0),
        "principal_point_err_px": float(np.hypot(K[0, 2] - K_true[0, 2], K[1, 2] - K_true[1, 2])),
        "mount_err_mm": 1e3 * float(np.linalg.norm(T[:3, 3] - T_true[:3, 3])),
        "mount_err_deg": float(np.degrees(np.linalg.norm(pin.log3(T[:3, :3].T @ T_true[:3, :3])))),
    }


def _initial_intrinsics(options: ProcedureOptions, setup: CameraSetup, rig: Rig) -> CameraIntrinsics | None:
    cam = _camera_of(rig, setup)
    path = options.intrinsics_file
    if path is None:
        candidate = intrinsics_file_path(options.out, setup.device)
        path = candidate if candidate.exists() else None
    if path is None:
        return None
    k = cam.intrinsics
    return load_intrinsics_file(path, setup.device, rig=rig.config.kind, width_px=k.width_px, height_px=k.height_px)


def run_camera_procedure(
    camera: str, options: ProcedureOptions, *, intrinsics_only: bool, console: Console | None = None
) -> ProcedureRun:
    """Collect, calibrate and write (``intrinsics_only``: ``<device>_intrinsics.json``; else the
    full ``<device>.json`` with the mount pose). Returns the run."""
    setup = camera_setup(camera)
    console = console or Console()
    out = Path(options.out)
    with contextlib.ExitStack() as stack:
        rig = stack.enter_context(open_calibration_rig(options.rig, options.seed, _board_extra(setup)))
        initial = None if intrinsics_only else _initial_intrinsics(options, setup, rig)
        views = collect_camera_views(rig, setup, options, console)
        k = _camera_of(rig, setup).intrinsics
        result = calibrate_camera_views(
            setup, views, k.width_px, k.height_px, initial=initial, refine_intrinsics=options.refine_intrinsics
        )
        kind = rig.config.kind
        truth_errors = sim_truth_errors(rig, setup, result)
    name = "intrinsics" if intrinsics_only else ("handeye" if setup.eye_in_hand else "fixed")
    views_path = save_views(out / f"{setup.device}_{name}_views.npz", views)
    source = _source(setup, options, views_path, len(views))
    he = result.hand_eye
    quality = calibration_quality(result, intrinsics_only=intrinsics_only)
    if intrinsics_only:
        path = write_intrinsics_file(
            intrinsics_file_path(out, setup.device), setup.device, kind, result.intrinsics, source, quality
        )
        extra: dict[str, Any] = {"method": f"calibrateCamera + robot-constrained bundle ({he.method})"}
    else:
        source["intrinsics"] = "fitted to these views" if initial is None else "from the intrinsics file, refined"
        camera_calibration = CameraCalibration(result.intrinsics, setup.mount, he.T)
        path = write_camera_file(
            out, setup.device, kind, camera_calibration, f"charuco_hand_eye:{he.method}", source, quality
        )
        extra = {"method": he.method, "consistency_mm": he.spread_mm, "consistency_deg": he.spread_deg}
    extra.update({f"sim_truth_{key}": value for key, value in truth_errors.items()})
    report = write_procedure_report(options, setup, name, result, extra)
    if truth_errors:
        console.print(
            "against the simulator's truth: " + ", ".join(f"{k} {v:.3f}" for k, v in truth_errors.items()),
            highlight=False,
        )
    console.print(f"wrote {path} and {report}", highlight=False)
    return ProcedureRun(result, path, report, truth_errors)
