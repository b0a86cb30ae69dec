# ruff: noqa: RUF009
# (pbhw.config.param() is a dataclasses.field() factory with validation metadata.)
"""The colour-cue detector: plain colour cues (OpenCV HSV) thresholded, the mask cleaned with
morphology, the largest connected component that passes the area and ``require`` tests boxed.

Its parameters are the validated dataclasses :class:`HsvRange` and :class:`ColorCueParams`;
the per-task defaults (tuned on the sim renders, 320x240) are in :mod:`pbhw.sensing.task_cues`.
Images and boxes follow :mod:`pbhw.sensing.detection`'s conventions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from pbhw.config import check, param
from pbhw.errors import ConfigError
from pbhw.sensing.detection import BoundingBox, Detector, FrameCheckParams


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
