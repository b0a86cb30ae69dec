"""``pbhw calibrate``: the calibration procedures' command line.

pbhw calibrate intrinsics --camera finger|fixed [--out DIR] [--seed N] [--views N] ...
pbhw calibrate handeye     [--out DIR] ...      finger camera on the flange (eye-in-hand)
pbhw calibrate fixed       [--out DIR] ...      fixed camera in the base frame (eye-to-hand)
pbhw calibrate triangulation [--calibration DIR] [--out DIR] ...
pbhw calibrate led | reward                      (pbhw.calibration.led_command / reward_command)

Each camera command writes into ``--out`` (default ``out/calibration``) the file the sensing
pipeline loads (``finger_camera.json`` / ``fixed_camera.json``; ``intrinsics`` writes
``<device>_intrinsics.json``), the views it used and a report. On the sim rig the defaults run
in well under a minute. Modules are imported when a command runs, so ``--help`` is instant.
"""

from __future__ import annotations

import argparse
import importlib
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rich.console import Console

    from pbhw.calibration.camera_procedures import ProcedureOptions

DEFAULT_OUT = Path("out") / "calibration"
OTHER_COMMAND_MODULES = ("pbhw.calibration.led_command", "pbhw.calibration.reward_command")
"""Sub-command modules of the LED and reward-sensor calibrations; each has ``add_parser(subparsers)``."""


def _vec3(text: str) -> tuple[float, float, float]:
    parts = text.replace(",", " ").split()
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected three numbers 'X,Y,Z', got {text!r}")
    try:
        x, y, z = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected three numbers 'X,Y,Z', got {text!r}") from None
    return (x, y, z)


def _common(p: argparse.ArgumentParser, *, views: bool = True) -> None:
    p.add_argument("--rig", default="sim", help="sim (default), bench, or a rig config file")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, metavar="DIR",
                   help=f"output folder: calibration files, views, report (default {DEFAULT_OUT})")  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="seed of the poses and of the sim rig (default 0)")
    p.add_argument("--quiet", action="store_true", help="no per-view feedback")
    if views:
        p.add_argument("--views", type=int, default=12, help="views to collect (default 12)")
        p.add_argument("--poses", type=int, default=0, help="poses to plan (default 2.2 x views; some are unreachable)")
        p.add_argument("--min-coverage", type=float, default=0.75,
                       help="fraction of the image grid the board corners must cover (default 0.75)")  # fmt: skip


def _finger_plan(p: argparse.ArgumentParser) -> None:
    p.add_argument("--board-centre", type=_vec3, default=None, metavar="X,Y,Z",
                   help="where the table board's centre is, base frame [m] (default: the sim layout)")  # fmt: skip


def _fixed_plan(p: argparse.ArgumentParser) -> None:
    p.add_argument("--region-centre", type=_vec3, default=None, metavar="X,Y,Z",
                   help="centre of the region the board is presented in, base frame [m]")  # fmt: skip
    p.add_argument("--facing", type=_vec3, default=None, metavar="X,Y,Z",
                   help="direction from that region towards the fixed camera, base frame")  # fmt: skip


def _extrinsics_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--intrinsics", type=Path, default=None, metavar="FILE",
                   help="start from this intrinsics file (default: <out>/<device>_intrinsics.json if present, "
                   "else fitted to the views)")  # fmt: skip
    p.add_argument("--fix-intrinsics", action="store_true", help="do not refine the intrinsics with the hand-eye")


def _options(args: argparse.Namespace) -> ProcedureOptions:
    from dataclasses import replace

    from pbhw.calibration.calibration_poses import BeforeCameraPlan, OverBoardPlan
    from pbhw.calibration.camera_procedures import ProcedureOptions

    over, before = OverBoardPlan(), BeforeCameraPlan()
    if getattr(args, "board_centre", None) is not None:
        over = replace(over, board_centre_base_m=args.board_centre)
    if getattr(args, "region_centre", None) is not None:
        before = replace(before, region_centre_base_m=args.region_centre)
    if getattr(args, "facing", None) is not None:
        before = replace(before, facing_base=args.facing)
    return ProcedureOptions(
        out=args.out,
        rig=args.rig,
        seed=args.seed,
        views=args.views,
        poses=args.poses,
        min_coverage=args.min_coverage,
        over_board=over,
        before_camera=before,
        intrinsics_file=getattr(args, "intrinsics", None),
        refine_intrinsics=not getattr(args, "fix_intrinsics", False),
    )


def _console(args: argparse.Namespace) -> Console:
    from rich.console import Console

    return Console(quiet=args.quiet)


def _cmd_camera(args: argparse.Namespace, camera: str, intrinsics_only: bool) -> int:
    from pbhw.calibration.camera_procedures import run_camera_procedure

    run_camera_procedure(camera, _options(args), intrinsics_only=intrinsics_only, console=_console(args))
    return 0


def _cmd_intrinsics(args: argparse.Namespace) -> int:
    return _cmd_camera(args, args.camera, intrinsics_only=True)


def _cmd_handeye(args: argparse.Namespace) -> int:
    return _cmd_camera(args, "finger", intrinsics_only=False)


def _cmd_fixed(args: argparse.Namespace) -> int:
    return _cmd_camera(args, "fixed", intrinsics_only=False)


def _cmd_triangulation(args: argparse.Namespace) -> int:
    from pbhw.calibration.triangulation_check import TriangulationCheckOptions, run_triangulation_check

    options = TriangulationCheckOptions(
        calibration_dir=args.calibration or args.out, out=args.out, rig=args.rig, seed=args.seed, targets=args.targets
    )
    run = run_triangulation_check(options, console=_console(args))
    limit = args.max_median_error_mm
    return 0 if limit is None or run.figures["median_error_mm"] <= limit else 1


def add_calibrate_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``pbhw calibrate`` and its sub-commands on the top-level ``subparsers``."""
    cal = subparsers.add_parser(
        "calibrate",
        help="calibration procedures: camera intrinsics, hand-eye, fixed camera, triangulation check, LED, reward",
        description="Calibrate the rig's cameras and sensors; each command writes a versioned calibration file "
        "(that the sensing code loads) and a report.",
    )
    sub = cal.add_subparsers(dest="calibrate_command", required=True)

    intr = sub.add_parser(
        "intrinsics",
        help="camera intrinsics from a ChArUco board (calibrateCamera, outlier views rejected)",
        description="Collect ChArUco views (finger camera: board on the table, the robot moves the camera; fixed "
        "camera: board on the finger, the robot presents it) and fit K and radial distortion; writes "
        "<out>/<device>_intrinsics.json.",
    )
    intr.add_argument("--camera", required=True, choices=("finger", "fixed"), help="which camera")
    _common(intr)
    _finger_plan(intr)
    _fixed_plan(intr)
    intr.set_defaults(func=_cmd_intrinsics)

    he = sub.add_parser(
        "handeye",
        help="finger camera relative to the flange (calibrateHandEye, methods compared)",
        description="Eye-in-hand: the robot moves the finger camera over the table board with rotations about "
        "non-parallel axes; every calibrateHandEye method is scored, the best is bundle-adjusted; writes "
        "<out>/finger_camera.json.",
    )
    _common(he)
    _finger_plan(he)
    _extrinsics_options(he)
    he.set_defaults(func=_cmd_handeye)

    fx = sub.add_parser(
        "fixed",
        help="fixed camera relative to the robot base (eye-to-hand)",
        description="Eye-to-hand: the robot presents the finger-mounted board to the fixed camera; calibrateHandEye "
        "on inverted robot poses and calibrateRobotWorldHandEye are scored, the best is bundle-adjusted; writes "
        "<out>/fixed_camera.json.",
    )
    _common(fx)
    _fixed_plan(fx)
    _extrinsics_options(fx)
    fx.set_defaults(func=_cmd_fixed)

    tri = sub.add_parser(
        "triangulation",
        help="3-D error of the pipeline's triangulation with the calibrated parameters, over the workspace",
        description="Move a target through the workspace, triangulate it from both cameras with the calibration in "
        "--calibration, and report the error against its true position (table, plot, report).",
    )
    _common(tri, views=False)
    tri.add_argument("--calibration", type=Path, default=None, metavar="DIR",
                     help="folder with finger_camera.json and fixed_camera.json (default: --out)")  # fmt: skip
    tri.add_argument("--targets", type=int, default=12, help="target positions (default 12)")
    tri.add_argument("--max-median-error-mm", type=float, default=None,
                     help="exit 1 if the median error exceeds this [mm]")  # fmt: skip
    tri.set_defaults(func=_cmd_triangulation)

    for name in OTHER_COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # that calibration is not installed (yet); the others still work
                continue
            raise
        module.add_parser(sub)
