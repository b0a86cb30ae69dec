"""Calibration pose generation: where the robot puts the camera (or the board) for each view.

Two view geometries, both seeded and deterministic:

* :func:`camera_over_board_poses` (finger camera, board lying still): the end-effector (the
  fingertip; the finger camera looks out along its z axis) at a distance from the board's
  centre, tilted away from the board normal in every direction, aimed at points spread over
  the board (so the board lands in every part of the image), and rolled about its own axis;
* :func:`board_before_camera_poses` (fixed camera, board carried on the finger): the board's
  centre spread over a region in front of the fixed camera, its face turned towards the camera
  and tilted and rolled about it.

The rotations of every generated set span non-parallel axes (tilts about two horizontal axes
and rolls about the viewing axis); :func:`require_rotation_diversity` enforces it, for the
generated poses before the arm moves and again for the measured poses before hand-eye: with
all rotations about one axis, the translation of the hand-eye transform along that axis is
unobservable.

Frames: ``T_base_ee`` is the end-effector (``fingertip``) pose in the base frame; the
fingertip points along its +z axis.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from pbhw.errors import CalibrationError
from pbhw.samples import FloatArray

MIN_ROTATION_DEG = 5.0
"""Relative rotations smaller than this carry no axis information and are ignored."""

MIN_AXIS_SPREAD_DEG = 20.0
"""The relative rotation axes must spread at least this much (the largest angle between two
of them, sign ignored)."""


def _rot(axis: FloatArray, angle_rad: float) -> FloatArray:
    return np.asarray(pin.exp3(np.asarray(axis, dtype=float) * angle_rad))


def _frame_looking_along(z: FloatArray, x_hint: FloatArray) -> FloatArray:
    """Rotation whose z column is ``z`` and whose x column is ``x_hint`` made orthogonal."""
    z = z / np.linalg.norm(z)
    x = x_hint - (x_hint @ z) * z
    if np.linalg.norm(x) < 1e-6:
        raise CalibrationError(f"pose generation: the x reference {x_hint} is parallel to the viewing axis {z}")
    x /= np.linalg.norm(x)
    return np.column_stack((x, np.cross(z, x), z))


@dataclass(frozen=True)
class OverBoardPlan:
    """Views of a board lying still (finger camera intrinsics and hand-eye).

    Attributes:
        board_centre_base_m: Where the board's centre roughly is, base frame (3,), [m]; the
            operator's estimate (it only steers the views).
        board_normal_base: Printed face's normal (3,), base frame (default: up).
        distance_m: Range of end-effector distances from the aim point, [m].
        max_tilt_deg: Largest angle between the viewing axis and the board normal.
        aim_spread_m: Aim points are spread over +-this (x, y) around the centre, [m].
        max_roll_deg: Rolls about the viewing axis within +-this.
        x_reference_base: End-effector x axis at zero roll (base frame).
    """

    board_centre_base_m: tuple[float, float, float] = (0.38, -0.25, 0.0)
    board_normal_base: tuple[float, float, float] = (0.0, 0.0, 1.0)
    distance_m: tuple[float, float] = (0.10, 0.17)
    max_tilt_deg: float = 45.0
    aim_spread_m: tuple[float, float] = (0.06, 0.045)
    max_roll_deg: float = 30.0
    x_reference_base: tuple[float, float, float] = (1.0, 0.0, 0.0)


def camera_over_board_poses(plan: OverBoardPlan, n: int, rng: np.random.Generator) -> list[FloatArray]:
    """``n`` end-effector poses (4, 4) looking at the board (see :class:`OverBoardPlan`).

    Tilt directions go round the circle in order (golden-angle steps) so that any run of a
    few consecutive views already tilts about two axes; the magnitudes and rolls are random.
    """
    centre = np.asarray(plan.board_centre_base_m, dtype=float)
    normal = np.asarray(plan.board_normal_base, dtype=float)
    normal /= np.linalg.norm(normal)
    x_ref = np.asarray(plan.x_reference_base, dtype=float)
    u = x_ref - (x_ref @ normal) * normal
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    poses = []
    golden = math.pi * (3.0 - math.sqrt(5.0))
    for i in range(n):
        azimuth = i * golden
        tilt = math.radians(plan.max_tilt_deg) * math.sqrt(rng.uniform(0.1, 1.0)) if i else 0.0
        aim = centre + rng.uniform(-1, 1) * plan.aim_spread_m[0] * u + rng.uniform(-1, 1) * plan.aim_spread_m[1] * v
        axis = math.cos(azimuth) * u + math.sin(azimuth) * v  # tilt about a horizontal axis
        view_dir = _rot(axis, tilt) @ normal  # from the aim point to the camera
        distance = rng.uniform(*plan.distance_m)
        p = aim + distance * view_dir
        R = _frame_looking_along(-view_dir, x_ref)
        R = R @ _rot(np.array([0.0, 0.0, 1.0]), math.radians(rng.uniform(-plan.max_roll_deg, plan.max_roll_deg)))
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, p
        poses.append(T)
    return poses


@dataclass(frozen=True)
class BeforeCameraPlan:
    """Views of a board carried by the robot in front of a fixed camera (eye-to-hand).

    Attributes:
        region_centre_base_m: Centre of the region the board's centre is spread over, base
            frame (3,), [m].
        facing_base: Unit direction from the region towards the fixed camera (3,), base frame
            (the operator's estimate; the board's face is turned to it).
        region_half_m: Half extents of the region across the view (two axes) and along it, [m].
        max_tilt_deg: Largest tilt of the board's face away from ``facing_base``.
        max_roll_deg: Rolls of the board about its normal within +-this.
        T_ee_board_centre: Nominal mount of the board on the end-effector: pose (4, 4) of the
            board's centre frame (z = the printed face's normal) in the fingertip frame (CAD;
            it only steers the views, the calibration measures the true mount).
        up_base: Direction that is "up" in the camera image, for the zero roll.
    """

    region_centre_base_m: tuple[float, float, float] = (0.76, -0.22, 0.36)
    facing_base: tuple[float, float, float] = (0.6467, -0.5605, 0.5174)
    region_half_m: tuple[float, float, float] = (0.15, 0.11, 0.06)
    max_tilt_deg: float = 45.0
    max_roll_deg: float = 25.0
    T_ee_board_centre: tuple[tuple[float, ...], ...] = (
        (0.0, 0.0, 1.0, 0.06),
        (1.0, 0.0, 0.0, 0.0),
        (0.0, 1.0, 0.0, -0.05),
        (0.0, 0.0, 0.0, 1.0),
    )
    up_base: tuple[float, float, float] = (0.0, 0.0, -1.0)


def board_before_camera_poses(plan: BeforeCameraPlan, n: int, rng: np.random.Generator) -> list[FloatArray]:
    """``n`` end-effector poses (4, 4) that present the carried board to the fixed camera."""
    facing = np.asarray(plan.facing_base, dtype=float)
    facing /= np.linalg.norm(facing)
    centre = np.asarray(plan.region_centre_base_m, dtype=float)
    R_face = _frame_looking_along(facing, np.cross(np.asarray(plan.up_base, dtype=float), facing))
    a, b = R_face[:, 0], R_face[:, 1]
    T_ee_board = np.array(plan.T_ee_board_centre, dtype=float)
    T_board_ee = np.linalg.inv(T_ee_board)
    golden = math.pi * (3.0 - math.sqrt(5.0))
    poses = []
    for i in range(n):
        offset = rng.uniform(-1.0, 1.0, 3) * np.asarray(plan.region_half_m)
        p_board = centre + offset[0] * a + offset[1] * b + offset[2] * facing
        azimuth = i * golden
        tilt = math.radians(plan.max_tilt_deg) * math.sqrt(rng.uniform(0.1, 1.0)) if i else 0.0
        tilt_axis = math.cos(azimuth) * a + math.sin(azimuth) * b
        R_board = _rot(tilt_axis, tilt) @ R_face
        R_board = R_board @ _rot(np.array([0.0, 0.0, 1.0]), math.radians(rng.uniform(-1, 1) * plan.max_roll_deg))
        T_base_board = np.eye(4)
        T_base_board[:3, :3], T_base_board[:3, 3] = R_board, p_board
        poses.append(T_base_board @ T_board_ee)
    return poses


def rotation_axis_spread_deg(R_list: list[FloatArray]) -> tuple[float, int]:
    """The largest angle [deg] (sign ignored, so at most 90) between the rotation axes of the
    relative rotations among ``R_list`` (pairs rotated by >= MIN_ROTATION_DEG), and how many
    such pairs there are."""
    axes = []
    for Ra, Rb in itertools.combinations(R_list, 2):
        w = np.asarray(pin.log3(Ra.T @ Rb))
        angle = float(np.linalg.norm(w))
        if math.degrees(angle) >= MIN_ROTATION_DEG:
            axes.append(w / angle)
    if len(axes) < 2:
        return 0.0, len(axes)
    A = np.array(axes)
    cos = np.clip(np.abs(A @ A.T), 0.0, 1.0)
    return float(np.degrees(np.arccos(cos.min()))), len(axes)


def require_rotation_diversity(R_list: list[FloatArray], what: str) -> float:
    """Raise CalibrationError unless the rotations in ``R_list`` turn about non-parallel axes
    (:func:`rotation_axis_spread_deg` >= MIN_AXIS_SPREAD_DEG); returns the spread [deg]."""
    spread, pairs = rotation_axis_spread_deg(R_list)
    if pairs < 2:
        raise CalibrationError(
            f"{what}: degenerate motion: fewer than two pose pairs rotate by {MIN_ROTATION_DEG} deg or more; "
            "hand-eye needs the camera rotated between views, about at least two non-parallel axes "
            "(tilt it as well as rolling it)"
        )
    if spread < MIN_AXIS_SPREAD_DEG:
        raise CalibrationError(
            f"{what}: degenerate motion: all rotations are about one axis (their axes spread only {spread:.1f} deg, "
            f"need >= {MIN_AXIS_SPREAD_DEG} deg); the translation along that axis is unobservable. Add views "
            "rotated about a second, non-parallel axis (tilt the camera as well as rolling it)"
        )
    return spread
