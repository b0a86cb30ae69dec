# ruff: noqa: RUF009
# (pbhw.config.param() is a dataclasses.field() factory with validation metadata.)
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

The default detector, :class:`ColorCueDetector`, thresholds plain colour cues (OpenCV HSV),
cleans the mask with morphology and takes the largest connected component; its parameters are
the validated dataclasses :class:`HsvRange` and :class:`ColorCueParams`, with per-task
defaults in :data:`DEFAULT_CUES` (tuned on the sim renders, 320x240; the MJCF colours of the
objects are noted beside each). :func:`color_detectors` builds the far/near pair of a task;
:func:`cue_params_from_dict` builds one from a config table over the task's defaults.
"""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray

from pbhw.config import check, from_dict, param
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


# -- colour cues ----------------------------------------------------------------------------
@dataclass(frozen=True)
class HsvRange:
    """A colour range in HSV.

    Hue in [deg] on [0, 360] (0 = red, 60 = yellow, 120 = green, 240 = blue); a range with
    ``hue_min_deg > hue_max_deg`` wraps through 0 (e.g. 340..20 for red). Saturation and value
    in 8-bit counts [0, 255] (OpenCV's HSV of an RGB uint8 image: S = 255 (max - min) / max,
    V = max of R, G, B). All bounds inclusive.
    """

    hue_min_deg: float = param(0.0, bounds=(0.0, 360.0), doc="deg")
    hue_max_deg: float = param(360.0, bounds=(0.0, 360.0), doc="deg; < hue_min_deg wraps through 0")
    sat_min: int = param(0, bounds=(0, 255), doc="8-bit counts")
    sat_max: int = param(255, bounds=(0, 255), doc="8-bit counts")
    val_min: int = param(0, bounds=(0, 255), doc="8-bit counts")
    val_max: int = param(255, bounds=(0, 255), doc="8-bit counts")

    def __post_init__(self) -> None:
        if self.sat_min > self.sat_max:
            raise ConfigError("sat_min", f"{self.sat_min} must be <= sat_max = {self.sat_max}")
        if self.val_min > self.val_max:
            raise ConfigError("val_min", f"{self.val_min} must be <= val_max = {self.val_max}")

    def opencv_bounds(self) -> list[tuple[NDArray[np.uint8], NDArray[np.uint8]]]:
        """(lower, upper) pairs for ``cv2.inRange`` on OpenCV HSV (hue 0..179 = deg / 2): one
        pair, or two for a range that wraps through 0."""

        def pair(h0: int, h1: int) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
            lower = np.array([h0, self.sat_min, self.val_min], dtype=np.uint8)
            upper = np.array([h1, self.sat_max, self.val_max], dtype=np.uint8)
            return lower, upper

        h0 = min(179, math.ceil(self.hue_min_deg / 2.0))
        h1 = min(179, math.floor(self.hue_max_deg / 2.0))
        if self.hue_min_deg <= self.hue_max_deg:
            return [pair(h0, h1)]
        return [pair(h0, 179), pair(0, h1)]


@dataclass(frozen=True)
class ColorCueParams:
    """Parameters of one :class:`ColorCueDetector` (sizes for 320x240 images; scale them with
    the image for other sizes).

    Attributes:
        cue: The object's colour range.
        require: Optional second colour that must be in the frame (at least
            ``require_min_px`` pixels) and touch the chosen component (within
            ``require_margin_px``): a part of the object that tells it apart from look-alikes
            (the breaker housing is as grey as the robot's links and the floor; its red rocker
            mark is not).
        require_min_px: Pixels of ``require`` needed in the frame, in [px].
        require_margin_px: Largest distance from the component to ``require`` pixels, in
            [px] (Chebyshev; 0: they must overlap, which colour masks never do).
        require_margin_fraction: Adds this fraction of the marker's smaller side (the
            ``require`` pixels' extent without specks narrower than 3 px; the larger side is
            cut by the frame at close range) to ``require_margin_px``: the gap between the
            object and its marker (the breaker's black rocker between the housing and the red
            mark) grows with the object's scale in the image, which the marker's own size
            measures.
        require_join: Every component next to ``require`` joins the chosen one (no size or
            gap limit): they are all pieces of the object, cut apart by the part that carries
            the marker (at the touch the rocker splits the breaker housing into two strips at
            the image's corners).
        reconstruct: Opening by reconstruction: the box is that of the cue pixels before the
            opening that are 8-connected to the chosen (opened) component, so the opening
            removes specks without eroding the object's own thin parts (the strip of the
            breaker housing's top seen past the rocker from the fixed camera).
        open_px: Square kernel side of the morphological opening that removes specks, in
            [px] (0 or 1: none).
        close_px: Square kernel side of the closing that fills gaps, in [px] (0 or 1: none).
        min_area_px: Smallest accepted component area, in [px].
        max_area_fraction: Largest accepted component area as a fraction of the image.
        merge_gap_px, merge_gap_fraction: Components that come within
            ``merge_gap_px + merge_gap_fraction * max(w, h)`` [px] of the chosen component's
            pixels (w, h its size) join it if they are no larger than it: an object split by an
            occluder (the bottle's red crescent cut by the cap tab, the breaker's top cut by
            the rocker). The relative term follows the object's scale as the camera
            approaches. Both 0: no merging.
        merge_min_area_px: Smallest component that may join, in [px].
        max_components: A frame with more separate cue blobs than this (after morphology) is
            clutter (noise, texture), not an object: no detection.
        min_score: Smallest accepted score (the component's share of the cue pixels inside
            its own box, in [0, 1]): rejects clutter where blobs interleave (e.g. noise).
    """

    cue: HsvRange = param(HsvRange())
    require: HsvRange | None = None
    require_min_px: int = param(3, bounds=(1, 1_000_000), doc="px")
    require_margin_px: int = param(4, bounds=(0, 100), doc="px")
    require_margin_fraction: float = param(0.0, bounds=(0.0, 2.0), doc="of the marker's smaller side")
    require_join: bool = param(False)
    reconstruct: bool = param(False)
    open_px: int = param(3, bounds=(0, 31), doc="px")
    close_px: int = param(0, bounds=(0, 31), doc="px")
    min_area_px: int = param(12, bounds=(1, 1_000_000), doc="px")
    max_area_fraction: float = param(0.95, bounds=(0.0, 1.0), doc="of the image")
    min_score: float = param(0.3, bounds=(0.0, 1.0))
    max_components: int = param(100, bounds=(1, 1_000_000), doc="cue blobs per frame")
    merge_gap_px: int = param(0, bounds=(0, 1000), doc="px")
    merge_gap_fraction: float = param(0.0, bounds=(0.0, 10.0), doc="of the chosen component's larger side")
    merge_min_area_px: int = param(4, bounds=(1, 1_000_000), doc="px")


_MAX_COMPONENTS = 32  # components considered per frame, largest first
_SPECK_KERNEL = np.ones((3, 3), np.uint8)  # specks narrower than this do not size a marker


def _kernel(size_px: int) -> NDArray[np.uint8] | None:
    return None if size_px <= 1 else np.ones((size_px, size_px), dtype=np.uint8)


class ColorCueDetector(Detector):
    """Colour-cue detector (OpenCV): HSV threshold, opening/closing, largest connected
    component (8-connected) that passes the area and ``require`` tests.

    The box is the component's tight box; ``score`` is the component's share of the cue
    pixels inside that box (1 = nothing else of that colour overlaps it). A fraction of a
    millisecond per 320x240 frame on one core (see tests/sensing/test_detection.py).

    Args:
        params: Thresholds and morphology (validated here).
        name: Label for logs.
        plane: "far" or "near".
        frame_check: Whole-frame checks.
    """

    def __init__(
        self,
        params: ColorCueParams,
        name: str = "color",
        plane: str = "far",
        frame_check: FrameCheckParams | None = None,
    ) -> None:
        super().__init__(name, plane, frame_check)
        check(params, name)
        self.params = params
        self._cue_bounds = params.cue.opencv_bounds()
        self._require_bounds = params.require.opencv_bounds() if params.require is not None else None
        self._open = _kernel(params.open_px)
        self._close = _kernel(params.close_px)
        self._require_grow = _kernel(2 * params.require_margin_px + 1) if params.require_margin_px > 0 else None

    @staticmethod
    def _mask(hsv: NDArray[Any], bounds: list[tuple[NDArray[np.uint8], NDArray[np.uint8]]]) -> NDArray[Any]:
        mask = cv2.inRange(hsv, bounds[0][0], bounds[0][1])
        for lower, upper in bounds[1:]:
            mask = cv2.bitwise_or(mask, cv2.inRange(hsv, lower, upper))
        return mask

    def cue_mask(self, rgb: NDArray[np.uint8]) -> NDArray[Any]:
        """The cleaned cue mask (H, W) uint8 (255 = cue) of ``rgb``, for inspection."""
        hsv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)
        return self._clean(self._mask(hsv, self._cue_bounds))

    def _clean(self, mask: NDArray[Any]) -> NDArray[Any]:
        if self._open is not None:
            mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, self._open)
        if self._close is not None:
            mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, self._close)
        return mask

    def _detect(self, rgb: NDArray[np.uint8]) -> BoundingBox | None:
        p = self.params
        hsv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)
        raw = self._mask(hsv, self._cue_bounds)
        full = self._clean(raw)
        # Label only the region that holds cue pixels (most of the frame is background).
        ox, oy, rw, rh = cv2.boundingRect(full)
        if rw == 0 or rh == 0:
            return None
        mask = full[oy : oy + rh, ox : ox + rw]
        n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        if n <= 1 or n - 1 > p.max_components:
            return None  # nothing, or clutter (noise, texture) rather than an object
        stats = stats[1:]  # drop the background
        areas = stats[:, cv2.CC_STAT_AREA]
        order = np.argsort(-areas, kind="stable")[:_MAX_COMPONENTS]
        max_area = p.max_area_fraction * rgb.shape[0] * rgb.shape[1]
        touching: set[int] | None = None  # labels of the components next to the required colour
        if self._require_bounds is not None:
            touching = self._touching_required(hsv, labels, n, (ox, oy, rw, rh))
            if touching is None:
                return None
        for idx in order:
            area = int(areas[idx])
            if area < p.min_area_px:
                return None  # sorted: every further one is smaller
            if area > max_area:
                continue
            x0, y0, w, h = (int(v) for v in stats[idx, :4])
            x1, y1 = x0 + w, y0 + h  # exclusive, in the labelled region
            if touching is not None and int(idx) + 1 not in touching:
                continue
            chosen = [int(idx) + 1]
            gap = p.merge_gap_px + p.merge_gap_fraction * max(w, h)
            if gap > 0.0:
                x0, y0, x1, y1, area, merged = self._merge(labels, stats, int(idx), (x0, y0, x1, y1), area, gap)
                chosen += merged
            if p.require_join and touching is not None:
                for label in sorted(touching - set(chosen)):
                    piece = stats[label - 1]
                    if int(piece[cv2.CC_STAT_AREA]) < p.min_area_px:
                        continue
                    bx0, by0, bw, bh = (int(v) for v in piece[:4])
                    x0, y0, x1, y1 = min(x0, bx0), min(y0, by0), max(x1, bx0 + bw), max(y1, by0 + bh)
                    area += int(piece[cv2.CC_STAT_AREA])
                    chosen.append(label)
            if area > max_area:
                continue
            if p.reconstruct and self._open is not None:
                return self._reconstructed_box(raw, labels, stats, chosen, (ox, oy))
            score = area / cv2.countNonZero(mask[y0:y1, x0:x1])
            if score < p.min_score:
                return None
            w, h = x1 - x0, y1 - y0
            return BoundingBox(
                cx_px=ox + x0 + (w - 1) / 2.0, cy_px=oy + y0 + (h - 1) / 2.0, w_px=float(w), h_px=float(h), score=score
            )
        return None

    def _touching_required(
        self, hsv: NDArray[Any], labels: NDArray[Any], n: int, region: tuple[int, int, int, int]
    ) -> set[int] | None:
        """Labels of the components (in ``labels`` of the cue ``region`` (x, y, w, h)) within the
        require margin of ``require`` pixels; None when the frame holds too few of them."""
        p = self.params
        assert self._require_bounds is not None
        ox, oy, rw, rh = region
        H, W = hsv.shape[:2]
        if p.require_margin_fraction > 0.0:
            # The margin follows the marker's width (its extent without specks narrower than
            # 3 px, such as LED glints on the rocker); the dilation needs only the marker's
            # box grown by the margin.
            required = self._mask(hsv, self._require_bounds)
            if cv2.countNonZero(required) < p.require_min_px:
                return None
            qx, qy, qw, qh = cv2.boundingRect(required)
            marker = cv2.morphologyEx(required[qy : qy + qh, qx : qx + qw], cv2.MORPH_OPEN, _SPECK_KERNEL)
            _, _, mw, mh = cv2.boundingRect(marker)
            m = p.require_margin_px + math.floor(p.require_margin_fraction * min(mw, mh))
            wx0, wy0 = max(0, qx - m), max(0, qy - m)
            wx1, wy1 = min(W, qx + qw + m), min(H, qy + qh + m)
            required = required[wy0:wy1, wx0:wx1]
            if m > 0:  # a square dilation as a box sum (its cost does not grow with the margin)
                k = (2 * m + 1, 2 * m + 1)
                required = cv2.boxFilter(required, cv2.CV_32F, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
            near = np.zeros((rh, rw), dtype=bool)
            ix0, iy0 = max(ox, wx0), max(oy, wy0)
            ix1, iy1 = min(ox + rw, wx1), min(oy + rh, wy1)
            if ix1 > ix0 and iy1 > iy0:
                grown = required[iy0 - wy0 : iy1 - wy0, ix0 - wx0 : ix1 - wx0]
                near[iy0 - oy : iy1 - oy, ix0 - ox : ix1 - ox] = grown > 0
        else:
            # Only the cue region grown by the margin can hold required pixels that touch a
            # component: threshold and dilate that window, not the whole frame.
            m = p.require_margin_px
            wx0, wy0 = max(0, ox - m), max(0, oy - m)
            wx1, wy1 = min(W, ox + rw + m), min(H, oy + rh + m)
            required = self._mask(hsv[wy0:wy1, wx0:wx1], self._require_bounds)
            if cv2.countNonZero(required) < p.require_min_px:
                return None
            if self._require_grow is not None:
                required = cv2.dilate(required, self._require_grow)
            near = required[oy - wy0 : oy - wy0 + rh, ox - wx0 : ox - wx0 + rw] > 0
        hit = np.bincount(labels[near].ravel(), minlength=n)
        return {int(v) for v in np.flatnonzero(hit) if v > 0}

    def _reconstructed_box(
        self,
        raw: NDArray[Any],
        labels: NDArray[Any],
        stats: NDArray[Any],
        chosen: list[int],
        origin: tuple[int, int],
    ) -> BoundingBox | None:
        """The box of the pixels of the unopened cue mask ``raw`` (H, W) that are 8-connected
        to the components ``chosen`` of ``labels`` (the opened cue region at ``origin``; ``stats``
        without the background row): a
        flood fill of ``raw`` from one pixel of each (the opening only removes pixels, so each
        opened component lies inside one component of ``raw``)."""
        p = self.params
        if self._close is not None:
            raw = cv2.morphologyEx(raw, cv2.MORPH_CLOSE, self._close)
        ox, oy = origin
        filled = np.zeros((raw.shape[0] + 2, raw.shape[1] + 2), np.uint8)
        flags = 8 | cv2.FLOODFILL_MASK_ONLY | cv2.FLOODFILL_FIXED_RANGE | (1 << 8)
        area, x0, y0, x1, y1 = 0, raw.shape[1], raw.shape[0], 0, 0
        for label in chosen:
            bx, by, bw, bh = (int(c) for c in stats[label - 1, :4])
            k = int(np.argmax(labels[by : by + bh, bx : bx + bw] == label))  # a pixel of it
            u, v = ox + bx + k % bw, oy + by + k // bw
            if filled[v + 1, u + 1]:
                continue  # already reached from another piece
            n, _, _, (fx, fy, fw, fh) = cv2.floodFill(raw, filled, (u, v), 0, 0, 0, flags)
            area += int(n)
            x0, y0, x1, y1 = min(x0, fx), min(y0, fy), max(x1, fx + fw), max(y1, fy + fh)
        score = area / cv2.countNonZero(raw[y0:y1, x0:x1])
        if score < p.min_score:
            return None
        w, h = x1 - x0, y1 - y0
        return BoundingBox(x0 + (w - 1) / 2.0, y0 + (h - 1) / 2.0, float(w), float(h), score)

    def _merge(
        self,
        labels: NDArray[Any],
        stats: NDArray[Any],
        seed: int,
        box: tuple[int, int, int, int],
        area: int,
        gap: float,
    ) -> tuple[int, int, int, int, int, list[int]]:
        """Grow ``box`` (x0, y0, x1, y1 exclusive) of component ``seed`` (index into
        ``stats``, label ``seed + 1``) by every component of ``merge_min_area_px`` up to the
        seed's own area that has a pixel within ``gap`` [px] (Chebyshev) of the seed's pixels:
        the pieces of one object split by an occluder. Larger blobs (a look-alike floor or
        arm) and chains of blobs do not join. Returns the grown box, its area and the labels
        that joined."""
        p = self.params
        g = math.ceil(gap)
        height, width = labels.shape
        x0, y0, x1, y1 = box
        rx0, ry0, rx1, ry1 = max(0, x0 - g), max(0, y0 - g), min(width, x1 + g), min(height, y1 + g)
        roi = labels[ry0:ry1, rx0:rx1]
        grown = cv2.dilate((roi == seed + 1).astype(np.uint8), np.ones((2 * g + 1, 2 * g + 1), np.uint8))
        near = np.bincount(roi[(grown > 0) & (roi > 0)].ravel(), minlength=len(stats) + 1)
        joined: list[int] = []
        for label in np.flatnonzero(near):
            i = int(label) - 1
            piece = int(stats[i, cv2.CC_STAT_AREA])
            if i == seed or piece < p.merge_min_area_px or piece > stats[seed, cv2.CC_STAT_AREA]:
                continue
            bx0, by0, bw, bh = (int(v) for v in stats[i, :4])
            x0, y0, x1, y1 = min(x0, bx0), min(y0, by0), max(x1, bx0 + bw), max(y1, by0 + bh)
            area += piece
            joined.append(int(label))
        return x0, y0, x1, y1, area, joined


# -- per-task defaults ----------------------------------------------------------------------
class TaskCues(NamedTuple):
    """The far- and near-plane colour cues of one task."""

    far: ColorCueParams
    near: ColorCueParams


# Rendered colours differ from the MJCF rgba by the lighting: top faces lit by the ceiling
# light and the camera headlight clip to white for light colours, faces lit by the ambient
# term alone are about 1/3 as bright. Hue is what survives both, so the cues are hue bands
# with generous value ranges.
DEFAULT_CUES: dict[str, TaskCues] = {
    "open_cap": TaskCues(
        # bottle_body / bottle_neck rgba (0.75, 0.08, 0.05): red, hue ~3 deg.
        # From above, most of it hides under the white cap: a thin crescent (so no opening),
        # which the tab may cut in two (so merge pieces across a tab-sized gap).
        far=ColorCueParams(
            cue=HsvRange(340.0, 20.0, 150, 255, 40, 255), open_px=0, min_area_px=12, merge_gap_fraction=2.0
        ),
        # cap_tab rgba (0.3, 0.7, 0.95): light blue, hue ~203 deg, S ~0.68 (lit: ~0.47).
        near=ColorCueParams(cue=HsvRange(170.0, 225.0, 70, 255, 60, 255), open_px=0, min_area_px=12),
    ),
    "turn_dial": TaskCues(
        # dial_panel rgba (0.2, 0.3, 0.6): blue, hue ~225 deg, S ~0.67.
        far=ColorCueParams(cue=HsvRange(205.0, 245.0, 110, 255, 25, 255), open_px=3, min_area_px=12),
        # dial_fin rgba (0.95, 0.6, 0.1): orange-yellow, hue ~35 deg, S ~0.9; the table
        # (0.62, 0.5, 0.38) has the same hue but S ~0.39.
        near=ColorCueParams(cue=HsvRange(20.0, 60.0, 170, 255, 60, 255), open_px=0, min_area_px=12),
    ),
    "turn_breaker": TaskCues(
        # breaker_housing rgba (0.85, 0.85, 0.8): light grey, white where lit from above. The
        # robot links (0.92, 0.93, 0.94) look the same, so the rocker's red mark must be in
        # the box.
        far=ColorCueParams(
            cue=HsvRange(0.0, 360.0, 0, 40, 70, 255),  # side faces in ambient light: V ~85
            require=HsvRange(340.0, 20.0, 150, 255, 60, 255),
            require_min_px=2,
            require_margin_px=8,  # the black rocker lies between the housing's top and the mark
            # ... and grows with the breaker's scale in the image: at the touch the rocker
            # fills the finger camera's view and the housing shows as two corner strips most
            # of the mark's width away from it, both pieces of the housing.
            require_margin_fraction=1.0,
            require_join=True,
            open_px=3,
            reconstruct=True,  # the fixed camera sees the housing's top past the rocker as a 3 px strip
            min_area_px=20,
            merge_gap_fraction=0.6,  # the rocker cuts the housing's top apart
        ),
        # breaker_mark rgba (0.9, 0.1, 0.1): red, hue 0 deg. The smallest part of the three
        # tasks (1 x 2.4 cm, 6 x 4 px from the fixed camera): as the finger covers it, a 2 x 2 px
        # corner must still count.
        near=ColorCueParams(cue=HsvRange(340.0, 20.0, 150, 255, 60, 255), open_px=0, min_area_px=4),
    ),
}


def default_cues(task: str) -> TaskCues:
    """The default far/near colour cues of ``task``; ConfigError for an unknown task."""
    try:
        return DEFAULT_CUES[task]
    except KeyError:
        raise ConfigError("task", f"no colour cues for task {task!r}; valid tasks: {list(DEFAULT_CUES)}") from None


def cue_params_from_dict(task: str, plane: str, table: Mapping[str, Any], path: str = "") -> ColorCueParams:
    """Validated :class:`ColorCueParams` from a config table, over the defaults of ``task`` /
    ``plane``: keys given replace the default's (a ``cue`` or ``require`` sub-table is merged
    key by key). ConfigError names the dotted field of a bad value."""
    if plane not in PLANES:
        raise ConfigError("plane", f"unknown plane {plane!r}; valid: {list(PLANES)}")
    base = getattr(default_cues(task), plane)
    merged: dict[str, Any] = {}
    for f in dataclasses.fields(base):
        value = getattr(base, f.name)
        is_table = dataclasses.is_dataclass(value) and not isinstance(value, type)
        merged[f.name] = dataclasses.asdict(value) if is_table else value
    for key, value in table.items():
        if key in ("cue", "require") and isinstance(value, Mapping) and isinstance(merged.get(key), dict):
            merged[key] = {**merged[key], **value}
        else:
            merged[key] = value
    if merged.get("require") is None:
        merged.pop("require", None)
    return from_dict(ColorCueParams, merged, path or f"detection.{plane}")


class DetectorPair(NamedTuple):
    """The far- and near-plane detectors of one task (each usable on either camera)."""

    far: Detector
    near: Detector


def color_detectors(
    task: str, cues: TaskCues | None = None, frame_check: FrameCheckParams | None = None
) -> DetectorPair:
    """The colour-cue far/near detectors of ``task`` (``cues`` defaults to
    :func:`default_cues`). Use one pair per camera (they keep per-camera counters)."""
    cues = cues or default_cues(task)
    return DetectorPair(
        far=ColorCueDetector(cues.far, f"{task}/far", "far", frame_check),
        near=ColorCueDetector(cues.near, f"{task}/near", "near", frame_check),
    )
