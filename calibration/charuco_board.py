"""The ChArUco calibration board: its geometry, its printable image, and its detection.

One :class:`CharucoBoardSpec` describes a board (squares, square and marker size, ArUco
dictionary, the first marker id so that two boards in one scene never share a marker). The same
spec generates the board image (the printout on the bench, the texture in the sim) and detects
the board in camera frames with OpenCV 5.x's ``cv2.aruco.CharucoDetector``.

Board frame (OpenCV's): origin at the outer corner of the first square (the top-left corner of
the printed image), x along the ``squares_x`` direction (image right), y along ``squares_y``
(image down), z into the board (the printed face looks along -z). The printed image carries a
white margin of ``margin_m`` around the squares (a quiet zone for the marker detector); the
board origin is the squares' corner, not the margin's.

Detector outputs follow FACTS.md: in 5.x ``detectBoard`` returns corners ``(N, 2)`` and ids
``(N,)`` (4.x had ``(N, 1, 2)`` / ``(N, 1)``); both shapes are accepted.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np
from numpy.typing import NDArray

from pbhw.errors import CalibrationError
from pbhw.samples import FloatArray

MIN_CORNERS_FOR_POSE = 6
"""Fewest ChArUco corners (not all collinear) from which a board pose is computed."""


@dataclass(frozen=True)
class CharucoBoardSpec:
    """A ChArUco board.

    Attributes:
        squares_x, squares_y: Chessboard squares along the board's x and y.
        square_m: Edge of one chessboard square, [m].
        marker_m: Edge of one ArUco marker (inside the white squares), [m].
        dictionary: Name of the OpenCV predefined ArUco dictionary (``cv2.aruco.DICT_*``).
        first_marker_id: Id of the board's first marker (ids are consecutive from it).
        margin_m: White margin around the squares on the printed board, [m].
    """

    squares_x: int
    squares_y: int
    square_m: float
    marker_m: float
    dictionary: str = "DICT_4X4_100"
    first_marker_id: int = 0
    margin_m: float = 0.01

    def __post_init__(self) -> None:
        if self.squares_x < 3 or self.squares_y < 3:
            raise CalibrationError(f"board: need at least 3x3 squares, got {self.squares_x}x{self.squares_y}")
        if not 0.0 < self.marker_m < self.square_m:
            raise CalibrationError(f"board: marker_m {self.marker_m} must be in (0, square_m = {self.square_m})")
        if self.margin_m < 0.0:
            raise CalibrationError(f"board: margin_m must be >= 0, got {self.margin_m}")
        if not hasattr(cv2.aruco, self.dictionary):
            raise CalibrationError(f"board: unknown ArUco dictionary {self.dictionary!r} (use a cv2.aruco.DICT_* name)")
        dict_size = int(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary)).bytesList.shape[0])
        if self.first_marker_id < 0 or self.first_marker_id + self.n_markers > dict_size:
            raise CalibrationError(
                f"board: marker ids {self.first_marker_id}..{self.first_marker_id + self.n_markers - 1} do not fit "
                f"{self.dictionary} ({dict_size} markers)"
            )

    @property
    def n_markers(self) -> int:
        return (self.squares_x * self.squares_y) // 2

    @property
    def n_corners(self) -> int:
        """Inner chessboard corners: the points a view can contribute."""
        return (self.squares_x - 1) * (self.squares_y - 1)

    @property
    def pattern_size_m(self) -> tuple[float, float]:
        """(width, height) of the squares, [m]."""
        return self.squares_x * self.square_m, self.squares_y * self.square_m

    @property
    def printed_size_m(self) -> tuple[float, float]:
        """(width, height) of the printed board including its margin, [m]."""
        w, h = self.pattern_size_m
        return w + 2.0 * self.margin_m, h + 2.0 * self.margin_m

    @cached_property
    def board(self) -> cv2.aruco.CharucoBoard:
        """The OpenCV board object."""
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        ids = np.arange(self.first_marker_id, self.first_marker_id + self.n_markers, dtype=np.int32)
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_m, self.marker_m, dictionary, ids)

    @cached_property
    def corners_board_m(self) -> FloatArray:
        """Inner corners (n_corners, 3) in the board frame, [m], indexed by ChArUco corner id."""
        return np.asarray(self.board.getChessboardCorners(), dtype=float).reshape(-1, 3)

    @cached_property
    def detector(self) -> cv2.aruco.CharucoDetector:
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        charuco = cv2.aruco.CharucoParameters()
        charuco.minMarkers = 1
        return cv2.aruco.CharucoDetector(self.board, charuco, params)

    def image(self, px_per_square: int = 96) -> NDArray[np.uint8]:
        """The printable board, grayscale (H, W), margin included; ``px_per_square`` pixels
        per square edge (the margin is scaled alike)."""
        if px_per_square < 16:
            raise CalibrationError(f"board image: px_per_square must be >= 16, got {px_per_square}")
        margin_px = round(self.margin_m / self.square_m * px_per_square)
        size = (self.squares_x * px_per_square, self.squares_y * px_per_square)
        pattern = np.asarray(self.board.generateImage(size, marginSize=0, borderBits=1), dtype=np.uint8)
        bordered = cv2.copyMakeBorder(
            pattern, margin_px, margin_px, margin_px, margin_px, cv2.BORDER_CONSTANT, value=255
        )
        return np.asarray(bordered, dtype=np.uint8)

    def detect(self, image: NDArray[np.uint8]) -> BoardDetection:
        """The board's corners in ``image`` (RGB (H, W, 3) or grayscale (H, W)); an empty
        detection when the board is not seen."""
        gray = np.asarray(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image, dtype=np.uint8)
        corners, ids, _marker_corners, marker_ids = self.detector.detectBoard(gray)
        n_markers = 0 if marker_ids is None else int(np.asarray(marker_ids).size)
        if ids is None or corners is None or np.asarray(ids).size == 0:
            return BoardDetection(np.zeros(0, dtype=np.int32), np.zeros((0, 2)), np.zeros((0, 3)), n_markers)
        ids_flat = np.asarray(ids, dtype=np.int32).reshape(-1)
        uv = refine_corners(gray, np.asarray(corners, dtype=float).reshape(-1, 2))
        return BoardDetection(ids_flat, uv, self.corners_board_m[ids_flat], n_markers)


def refine_corners(gray: NDArray[np.uint8], uv_px: FloatArray) -> FloatArray:
    """Chessboard corners (N, 2) refined by ``cv2.cornerSubPix`` with a window scaled to the
    corner spacing in this image (half a spacing at most, so no window holds two corners).

    The detector's own refinement uses a fixed window that, on small squares (12-20 px),
    reaches the neighbouring squares' edges and leaves errors of several tenths of a pixel;
    a window of a quarter of the spacing brings them to about 0.1 px on rendered boards."""
    if len(uv_px) < 2:
        return uv_px
    d = np.linalg.norm(uv_px[:, None, :] - uv_px[None, :, :], axis=2)
    np.fill_diagonal(d, np.inf)
    spacing = float(np.median(d.min(axis=1)))
    half = int(np.clip(round(0.25 * spacing), 2, 8))
    pts = np.ascontiguousarray(uv_px, dtype=np.float32).reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-3)
    refined = cv2.cornerSubPix(gray, pts, (half, half), (-1, -1), criteria)
    return np.asarray(refined, dtype=float).reshape(-1, 2)


@dataclass(frozen=True)
class BoardDetection:
    """The ChArUco corners found in one image.

    Attributes:
        ids: ChArUco corner ids (N,).
        image_px: Their sub-pixel image positions (N, 2), OpenCV pixel-centre coordinates.
        board_m: The same corners in the board frame (N, 3), [m].
        n_markers: ArUco markers found (a board can be seen with too few corners).
    """

    ids: NDArray[np.int32]
    image_px: FloatArray
    board_m: FloatArray
    n_markers: int

    @property
    def n_corners(self) -> int:
        return int(self.ids.size)

    def usable(self, spec: CharucoBoardSpec, min_corners: int = MIN_CORNERS_FOR_POSE) -> bool:
        """Enough corners, not all on one line, for a board pose."""
        if self.n_corners < max(min_corners, MIN_CORNERS_FOR_POSE):
            return False
        return not bool(spec.board.checkCharucoCornersCollinear(self.ids.reshape(-1, 1)))


TABLE_BOARD = CharucoBoardSpec(squares_x=9, squares_y=7, square_m=0.020, marker_m=0.015, first_marker_id=0)
"""The board that lies on the table for the finger camera (fovy 90 deg, about 120 px focal
length at 320x240: seen from 0.11-0.2 m a square spans 12-20 px). 9 x 7 squares = 18 x 14 cm."""

FINGER_BOARD = CharucoBoardSpec(squares_x=7, squares_y=5, square_m=0.040, marker_m=0.030, first_marker_id=40)
"""The board carried on the finger for the fixed camera (fovy 59 deg, about 212 px focal length:
seen from 0.35-0.55 m a square spans 15-24 px). 7 x 5 squares = 28 x 20 cm. Its marker ids
follow the table board's, so the two are never confused."""
