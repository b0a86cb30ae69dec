"""Object detection: one bounding box (or none) per image, for the far and the near plane.

The blending state's b^f and b^n (paper section III-C) are the boxes of two detectors run on
each camera (the finger camera and the fixed camera):

* the **far-plane** detector finds the task object as a whole, seen from afar (the red
  ketchup-bottle body, the blue dial panel, the grey breaker housing);
* the **near-plane** detector finds the small part the finger acts on, seen at close range
  (the cap's light-blue push tab, the orange dial fin, the red mark on the breaker rocker).

Every detector implements :class:`Detector`: ``detect(rgb) -> BoundingBox | None``. It never
raises on bad input: a wrong dtype or shape, a black or saturated frame, or an internal
failure gives ``None`` and increments a counter in :attr:`Detector.counters`.

Images are RGB (H, W, 3) uint8, row 0 at the top, as the camera interfaces deliver them.
Boxes are in pixels in the OpenCV pixel-centre convention (pixel centres at integer
coordinates, u right along a row, v down): a box covering columns ``u0..u1`` and rows
``v0..v1`` inclusive has ``cx = (u0 + u1) / 2``, ``w = u1 - u0 + 1`` (likewise v/h).

The default detector thresholds plain colour cues (:mod:`pbhw.sensing.color_cue_detector`);
its per-task cues and the far/near pair of a task are in :mod:`pbhw.sensing.task_cues`; the
learned one is in :mod:`pbhw.sensing.learned_detector`.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray

from pbhw.config import check, param
from pbhw.errors import ConfigError
from pbhw.samples import FloatArray

PLANES = ("far", "near")
"""Detection planes: "far" (the object as a whole) and "near" (the part the finger acts on)."""

DETECTOR_COUNTERS = ("calls", "detections", "not_found", "invalid_input", "dark", "saturated", "errors")
"""Counters every detector keeps: each call ends in exactly one of detections, not_found,
invalid_input (wrong type, dtype, shape or size), dark, saturated, errors (an internal
failure, which is also returned as None)."""


# -- boxes ----------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class BoundingBox:
    """An axis-aligned box in an image, in [px] (pixel-centre convention, see module doc).

    Attributes:
        cx_px, cy_px: Centre (u right, v down) in [px].
        w_px, h_px: Width and height in [px] (a single pixel is 1 x 1).
        score: Confidence in [0, 1] (its meaning depends on the detector).
    """

    cx_px: float
    cy_px: float
    w_px: float
    h_px: float
    score: float = 1.0

    def as_array(self) -> FloatArray:
        """(cx, cy, w, h) in [px], the layout of b^f / b^n in the blending state."""
        return np.array([self.cx_px, self.cy_px, self.w_px, self.h_px])

    def edges(self) -> tuple[float, float, float, float]:
        """(left, top, right, bottom) pixel edges in [px] (left = u0 - 0.5, right = u1 + 0.5)."""
        return (
            self.cx_px - self.w_px / 2.0,
            self.cy_px - self.h_px / 2.0,
            self.cx_px + self.w_px / 2.0,
            self.cy_px + self.h_px / 2.0,
        )

    def iou(self, other: BoundingBox) -> float:
        """Intersection over union with ``other``, in [0, 1]."""
        ax0, ay0, ax1, ay1 = self.edges()
        bx0, by0, bx1, by1 = other.edges()
        inter = max(0.0, min(ax1, bx1) - max(ax0, bx0)) * max(0.0, min(ay1, by1) - max(ay0, by0))
        union = self.w_px * self.h_px + other.w_px * other.h_px - inter
        return inter / union if union > 0.0 else 0.0

    def centre_error_px(self, other: BoundingBox) -> float:
        """Distance between the two centres in [px]."""
        return math.hypot(self.cx_px - other.cx_px, self.cy_px - other.cy_px)


# -- the interface --------------------------------------------------------------------------
@dataclass(frozen=True)
class FrameCheckParams:
    """Whole-frame checks every detector runs before detecting (on a 1-in-4 subsample).

    Attributes:
        dark_mean_max: A frame whose mean intensity is at or below this (8-bit counts) is
            black (lens covered, camera off): no detection.
        saturated_fraction_min: A frame in which at least this fraction of pixels has every
            channel >= ``saturated_level`` is saturated: no detection.
        saturated_level: 8-bit level counted as saturated.
        min_size_px: Smallest accepted image width and height in [px].
    """

    dark_mean_max: float = param(6.0, bounds=(0.0, 255.0), doc="8-bit counts")
    saturated_fraction_min: float = param(0.9, bounds=(0.0, 1.0), doc="fraction of pixels")
    saturated_level: int = param(250, bounds=(1, 255), doc="8-bit counts")
    min_size_px: int = param(16, bounds=(1, 4096), doc="px")


class Detector(ABC):
    """A single-object detector: at most one box per image.

    Subclasses implement :meth:`_detect` on an image that already passed the input checks;
    :meth:`detect` is the public entry and never raises.

    Args:
        name: Label for logs (e.g. "open_cap/far").
        plane: "far" or "near".
        frame_check: Whole-frame checks (black / saturated frames, minimum size).
    """

    def __init__(self, name: str, plane: str, frame_check: FrameCheckParams | None = None) -> None:
        if plane not in PLANES:
            raise ConfigError("plane", f"unknown plane {plane!r}; valid: {list(PLANES)}")
        self.name = name
        self.plane = plane
        self.frame_check = frame_check or FrameCheckParams()
        check(self.frame_check, "frame_check")
        self.counters: dict[str, int] = dict.fromkeys(DETECTOR_COUNTERS, 0)

    def detect(self, rgb: Any) -> BoundingBox | None:
        """The box of the object in ``rgb`` (H, W, 3) uint8 RGB, or None when it is not found
        or the input is unusable (see :data:`DETECTOR_COUNTERS`). Never raises."""
        self.counters["calls"] += 1
        verdict = self._check_input(rgb)
        if verdict is not None:
            self.counters[verdict] += 1
            return None
        try:
            box = self._detect(rgb)
        except Exception:  # the loop must never die on one frame; counted, not hidden
            self.counters["errors"] += 1
            return None
        self.counters["detections" if box is not None else "not_found"] += 1
        return box

    def _check_input(self, rgb: Any) -> str | None:
        """The counter name of the reason to reject ``rgb``, or None when it is usable."""
        fc = self.frame_check
        if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            return "invalid_input"
        if rgb.shape[0] < fc.min_size_px or rgb.shape[1] < fc.min_size_px:
            return "invalid_input"
        sub = np.ascontiguousarray(rgb[::4, ::4])
        if sum(cv2.mean(sub)[:3]) / 3.0 <= fc.dark_mean_max:
            return "dark"
        level = fc.saturated_level
        saturated = cv2.countNonZero(cv2.inRange(sub, (level, level, level), (255, 255, 255)))
        if saturated >= fc.saturated_fraction_min * sub.shape[0] * sub.shape[1]:
            return "saturated"
        return None

    @abstractmethod
    def _detect(self, rgb: NDArray[np.uint8]) -> BoundingBox | None:
        """Detect on a checked image (H, W, 3) uint8 RGB."""

    def health_counters(self) -> dict[str, int]:
        """A copy of :attr:`counters`."""
        return dict(self.counters)


class DetectorPair(NamedTuple):
    """The far- and near-plane detectors of one task (each usable on either camera)."""

    far: Detector
    near: Detector
