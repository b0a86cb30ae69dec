"""Collecting calibration views with live feedback, until count and coverage suffice.

For each planned pose the robot moves (:class:`~pbhw.calibration.arm_poser.ArmPoser`), a frame
is captured at rest, and the board is detected. The operator sees, per view: the corners
found, the image coverage so far (the fraction of a grid of image cells that a detected corner
has fallen into), the pose coverage (how far apart the rotation axes between the kept views
are), the views accepted, and the running RMS reprojection error of a quick intrinsics fit.
Collection stops as soon as at least ``min_views`` views are accepted and the image coverage
reaches ``min_coverage``; running out of poses first is a
:class:`~pbhw.errors.CalibrationError` naming what is missing (too few views, too little
coverage, or a board never detected).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Protocol

import cv2
import numpy as np
from numpy.typing import NDArray
from rich.console import Console

from pbhw.calibration.arm_poser import ArmPoser, PlannedPose
from pbhw.calibration.calibration_poses import require_rotation_diversity, rotation_axis_spread_deg
from pbhw.calibration.charuco_board import BoardDetection, CharucoBoardSpec
from pbhw.errors import CalibrationError
from pbhw.interfaces import RgbCamera
from pbhw.samples import FloatArray


@dataclass(frozen=True)
class BoardView:
    """One accepted view.

    Attributes:
        index: Position in the collection order (0-based, counting rejected captures too).
        detection: The board's corners in the image.
        T_base_flange: Flange pose at the exposure (4, 4), [m].
        q_rad: Joint positions at the exposure (7,), [rad].
        time_s: Exposure time, [s].
    """

    index: int
    detection: BoardDetection
    T_base_flange: FloatArray
    q_rad: FloatArray
    time_s: float


@dataclass(frozen=True)
class CollectionCriteria:
    """When a collection is complete.

    Attributes:
        min_views: Accepted views needed.
        min_coverage: Fraction of the image grid cells a detected corner must have fallen in.
        min_corners: Corners a view needs to be accepted.
        grid: (columns, rows) of the coverage grid.
        min_axis_spread_deg: Pose coverage needed: the kept views' rotation axes must spread
            this much (hand-eye; 0 for intrinsics alone), [deg].
    """

    min_views: int = 12
    min_coverage: float = 0.8
    min_corners: int = 8
    grid: tuple[int, int] = (4, 3)
    min_axis_spread_deg: float = 0.0


@dataclass(frozen=True)
class ViewReport:
    """Feedback for one capture.

    Attributes:
        index: Capture index.
        n_corners: Corners detected.
        accepted: Whether the view was kept.
        reason: Why not (empty when accepted).
        views: Accepted views so far.
        coverage: Image coverage so far, in [0, 1].
        running_rms_px: RMS reprojection error of a quick intrinsics fit so far (NaN before 4 views).
        axis_spread_deg: Pose coverage: how far apart the rotation axes between the kept views'
            flange poses are so far (hand-eye needs them non-parallel), [deg].
    """

    index: int
    n_corners: int
    accepted: bool
    reason: str
    views: int
    coverage: float
    running_rms_px: float
    axis_spread_deg: float = 0.0


class CollectionFeedback(Protocol):
    """Where live feedback goes."""

    def view(self, report: ViewReport) -> None: ...

    def message(self, text: str) -> None: ...


@dataclass
class ConsoleFeedback:
    """Live feedback on a rich console (one line per capture)."""

    console: Console = field(default_factory=Console)
    target_views: int = 0

    def view(self, r: ViewReport) -> None:
        status = "[green]kept[/green]" if r.accepted else f"[yellow]skipped ({r.reason})[/yellow]"
        rms = "-" if np.isnan(r.running_rms_px) else f"{r.running_rms_px:.2f} px"
        self.console.print(
            f"view {r.index:2d}: {r.n_corners:2d} corners, {r.views}/{self.target_views} views, image "
            f"{100 * r.coverage:3.0f} %, axes {r.axis_spread_deg:2.0f} deg, RMS {rms}: {status}",
            highlight=False,
        )

    def message(self, text: str) -> None:
        self.console.print(text)


class CoverageGrid:
    """Which cells of a (columns, rows) grid over the image hold a detected corner."""

    def __init__(self, width_px: int, height_px: int, grid: tuple[int, int]) -> None:
        self.width_px, self.height_px = width_px, height_px
        self.cells: NDArray[np.bool_] = np.zeros((grid[1], grid[0]), dtype=bool)

    def add(self, image_px: FloatArray) -> None:
        rows, cols = self.cells.shape
        c = np.clip((image_px[:, 0] / self.width_px * cols).astype(int), 0, cols - 1)
        r = np.clip((image_px[:, 1] / self.height_px * rows).astype(int), 0, rows - 1)
        self.cells[r, c] = True

    @property
    def fraction(self) -> float:
        return float(self.cells.mean())


def quick_rms_px(views: list[BoardView], width_px: int, height_px: int) -> float:
    """RMS reprojection error [px] of a pinhole-only fit (no distortion) to ``views``."""
    obj = [v.detection.board_m.astype(np.float32) for v in views]
    img = [v.detection.image_px.astype(np.float32) for v in views]
    flags = cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST
    try:
        rms, *_ = cv2.calibrateCamera(obj, img, (width_px, height_px), None, None, flags=flags)
    except cv2.error:
        return float("nan")
    return float(rms)


def plan_in_order(poser: ArmPoser, poses: Iterable[FloatArray]) -> tuple[list[PlannedPose], int]:
    """The reachable poses, ordered greedily so that each move is the shortest in joint space
    from the one before (less travel, shorter collection), and how many were unreachable."""
    planned: list[PlannedPose] = []
    unreachable = 0
    for T in poses:
        p = poser.plan(T, q_seed=poser.q_home_rad)
        if p is None:
            unreachable += 1
        else:
            planned.append(p)
    ordered: list[PlannedPose] = []
    q = poser.state.q
    while planned:
        k = int(np.argmin([np.abs(p.q_rad - q).max() for p in planned]))
        ordered.append(planned.pop(k))
        q = ordered[-1].q_rad
    return ordered, unreachable


def collect_views(
    poser: ArmPoser,
    camera: RgbCamera,
    board: CharucoBoardSpec,
    poses: Iterable[FloatArray],
    criteria: CollectionCriteria,
    feedback: CollectionFeedback,
) -> list[BoardView]:
    """Move through ``poses`` (end-effector poses (4, 4); unreachable ones are skipped) until
    ``criteria`` are met; returns the accepted views. CalibrationError when the poses run out
    first."""
    size = camera.intrinsics
    grid = CoverageGrid(size.width_px, size.height_px, criteria.grid)
    views: list[BoardView] = []
    captures = detected = 0
    rms, spread = float("nan"), 0.0
    plan, unreachable = plan_in_order(poser, poses)
    if not plan:
        raise CalibrationError(
            f"{camera.name}: none of the {unreachable} calibration poses is reachable; move the board (or the "
            "region it is presented in) towards the middle of the workspace"
        )
    for planned in plan:
        poser.move_to(planned)
        frame = poser.capture(camera)
        det = board.detect(np.asarray(frame.image.rgb))
        index = captures
        captures += 1
        detected += det.n_corners > 0
        reason = ""
        if det.n_corners == 0:
            reason = "board not found"
        elif not det.usable(board, criteria.min_corners):
            reason = f"too few corners (< {criteria.min_corners}) or collinear"
        if not reason:
            views.append(BoardView(index, det, frame.T_base_flange, frame.q_rad, frame.image.time))
            grid.add(det.image_px)
            if len(views) >= 4:
                rms = quick_rms_px(views, size.width_px, size.height_px)
            spread = rotation_axis_spread_deg([v.T_base_flange[:3, :3] for v in views])[0]
        feedback.view(ViewReport(index, det.n_corners, not reason, reason, len(views), grid.fraction, rms, spread))
        enough_poses = spread >= criteria.min_axis_spread_deg
        if len(views) >= criteria.min_views and grid.fraction >= criteria.min_coverage and enough_poses:
            feedback.message(
                f"{camera.name}: {len(views)} views, coverage {100 * grid.fraction:.0f} %: enough, collection done"
            )
            return views
    if captures and not detected:
        raise CalibrationError(
            f"{camera.name}: the board was never detected in {captures} views; check that the board is in the "
            "camera's view and lit, and that the board options (squares, sizes, dictionary, first marker id) "
            "match the printed board"
        )
    if len(views) < criteria.min_views:
        raise CalibrationError(
            f"{camera.name}: only {len(views)} usable views of {captures} captures ({unreachable} poses unreachable); "
            f"need {criteria.min_views}. Run with more views (--views), or bring the board closer to the "
            "middle of the reachable workspace"
        )
    if grid.fraction >= criteria.min_coverage:
        require_rotation_diversity([v.T_base_flange[:3, :3] for v in views], f"{camera.name} views")
    raise CalibrationError(
        f"{camera.name}: the views cover only {100 * grid.fraction:.0f} % of the image (need "
        f"{100 * criteria.min_coverage:.0f} %); add views that put the board near the image corners"
    )
