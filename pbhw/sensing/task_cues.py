"""Per-task colour cues: the far- and near-plane :class:`~pbhw.sensing.color_cue_detector.ColorCueParams`
of each task in :data:`DEFAULT_CUES` (tuned on the sim renders, 320x240; the MJCF colours of the
objects are noted beside each). :func:`color_detectors` builds the far/near pair of a task;
:func:`cue_params_from_dict` builds one from a config table over the task's defaults.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, NamedTuple

from pbhw.config import from_dict
from pbhw.errors import ConfigError
from pbhw.sensing.color_cue_detector import ColorCueDetector, ColorCueParams, HsvRange
from pbhw.sensing.detection import PLANES, DetectorPair, FrameCheckParams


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
