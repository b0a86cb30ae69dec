"""The calibration file format: one versioned, stamped JSON format for every calibration.

A file holds one calibration of one device::

    {
      "format": "pbhw-calibration",
      "format_version": 1,
      "kind": "camera",                        # camera | led_threshold | reward_sensors
      "device": "finger_camera",               # the rig's device name
      "rig": "sim",                            # rig kind or bench name
      "created_utc": "2026-12-12T07:00:00Z",
      "software_version": "0.1.0",
      "method": "sim_ground_truth",            # how it was obtained
      "source": {...},                         # the data it was computed from, or a pointer
      "quality": {...},                        # figures of merit (e.g. rms_reprojection_px)
      "values": {...}                          # the calibration itself (schema per kind)
    }

Loading checks the schema (no key missing, none unknown), types, units (in the key names),
finiteness (``quality`` and ``source`` too), shapes, physically plausible camera values and
that the device, kind, rig and image size match what the caller expects; a stale file (older
than ``max_age_days``) or a mismatch is a :class:`~pbhw.errors.CalibrationError` that names
the key, the valid range and what to do, never a silent fallback. Files are written atomically
(temporary name, fsync, rename).
"""

from __future__ import annotations

import datetime as dt
import json
import math
import os
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pbhw.durable_file import write_text_durably
from pbhw.errors import CalibrationError
from pbhw.samples import CameraIntrinsics, FloatArray

FORMAT = "pbhw-calibration"
FORMAT_VERSION = 1
KINDS = ("camera", "led_threshold", "reward_sensors")
FILE_KEYS = (
    "format",
    "format_version",
    "kind",
    "device",
    "rig",
    "created_utc",
    "software_version",
    "method",
    "source",
    "quality",
    "values",
)
"""Every key of a calibration file (all required, no other allowed)."""

CAMERA_INTRINSICS_KEYS = ("width_px", "height_px", "K_px", "dist")
CAMERA_MOUNT_KEYS = ("mount", "T_mount_optical_m")
IMAGE_SIZE_PX = (1, 65536)
"""Valid image width and height [px]."""
FOCAL_PER_IMAGE_SIZE = (0.5 / math.tan(math.radians(85.0)), 0.5 / math.tan(math.radians(0.5)))
"""fx / width and fy / height: a field of view from 170 deg down to 1 deg."""
RADIAL_DISTORTION_MAX = 100.0
"""|k1|, |k2|, |k3| (OpenCV's model): real lenses fit well inside it; 1e30 is a broken fit."""
TANGENTIAL_DISTORTION_MAX = 1.0
"""|p1|, |p2|: a decentred lens has a few 1e-3."""
MOUNT_DISTANCE_MAX_M = 10.0
"""How far a camera can be from its mount frame (flange or robot base) in a lab cell [m]."""


@dataclass(frozen=True)
class CalibrationFile:
    """One calibration, as stored."""

    kind: str
    device: str
    rig: str
    values: dict[str, Any]
    method: str
    created_utc: str = field(default_factory=lambda: dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"))
    software_version: str = "0.1.0"
    source: dict[str, Any] = field(default_factory=dict)
    quality: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "kind": self.kind,
            "device": self.device,
            "rig": self.rig,
            "created_utc": self.created_utc,
            "software_version": self.software_version,
            "method": self.method,
            "source": self.source,
            "quality": self.quality,
            "values": self.values,
        }


_TYPE_NAMES = {str: "a string", dict: "an object", int: "an integer", list: "a list"}


def _require(data: dict[str, Any], key: str, kind: type, where: str) -> Any:
    """``data[key]``, which must be a ``kind`` (not a bool for an int); CalibrationError naming
    the key if missing or of another type."""
    if key not in data:
        raise CalibrationError(f"{where}: missing key {key!r}")
    value = data[key]
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        raise CalibrationError(f"{where}: {key!r} must be {_TYPE_NAMES.get(kind, kind.__name__)}, got {value!r}")
    return value


def _require_int(data: dict[str, Any], key: str, where: str, lo: int, hi: int, unit: str) -> int:
    """``data[key]``, an integer in [lo, hi] (not a bool, not a float such as NaN or 240.0)."""
    if key not in data:
        raise CalibrationError(f"{where}: missing key {key!r}")
    value = data[key]
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise CalibrationError(f"{where}: {key!r} must be an integer in [{lo}, {hi}] {unit}, got {value!r}")
    return value


def _check_keys(data: dict[str, Any], allowed: tuple[str, ...], where: str, what: str = "") -> None:
    unknown = [k for k in data if k not in allowed]
    if unknown:
        raise CalibrationError(
            f"{where}: unknown key {unknown[0]!r}{' in ' + what if what else ''}; valid keys: {list(allowed)}"
        )


def _has_bool(value: Any) -> bool:
    if isinstance(value, bool | np.bool_):
        return True
    return isinstance(value, list | tuple) and any(_has_bool(v) for v in value)


def finite_array(value: Any, shape: tuple[int, ...], where: str) -> FloatArray:
    """``value`` as a float array of ``shape``; CalibrationError if missing (None), not
    numbers (strings, bools), of another shape, or not finite."""
    if value is None:
        raise CalibrationError(f"{where}: missing")
    if _has_bool(value):
        raise CalibrationError(f"{where}: must be numbers, got a bool in {value!r}")
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{where}: must be numbers: {exc}") from exc
    if arr.shape != shape:
        raise CalibrationError(f"{where}: expected shape {shape}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise CalibrationError(f"{where}: contains NaN or Inf; recalibrate (pbhw calibrate ...)")
    return arr


def _require_array(data: dict[str, Any], key: str, shape: tuple[int, ...], where: str) -> FloatArray:
    if key not in data:
        raise CalibrationError(f"{where}: missing key {key!r}")
    return finite_array(data[key], shape, f"{where}: {key}")


def _check_finite_tree(value: Any, where: str) -> None:
    """CalibrationError naming the first NaN/Inf number anywhere in ``value`` (nested objects
    and lists), e.g. ``quality.hand_eye.consistency_mm``."""
    if isinstance(value, float) and not math.isfinite(value):
        raise CalibrationError(f"{where} is NaN or Inf; recalibrate (pbhw calibrate ...)")
    if isinstance(value, dict):
        for k, v in value.items():
            _check_finite_tree(v, f"{where}.{k}")
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _check_finite_tree(v, f"{where}[{i}]")


def write_calibration(path: str | Path, calib: CalibrationFile) -> Path:
    """Write ``calib`` to ``path`` atomically (replacing a file there: a calibration command's
    own output)."""
    return write_text_durably(path, json.dumps(calib.to_json(), indent=2, allow_nan=False) + "\n")


def create_calibration(path: str | Path, calib: CalibrationFile) -> bool:
    """Write ``calib`` to ``path`` only if no file is there; True if written, False if one was
    (it is left as it was). Atomic and exclusive: the complete file is written under a private
    name and hard-linked to ``path``, so of two processes filling the same folder one wins and
    neither replaces the other's file, nor a calibrated one."""
    path = Path(path)
    if path.exists():
        return False
    private = path.with_name(f".{path.name}.{uuid.uuid4().hex}.new")
    write_calibration(private, calib)
    try:
        os.link(private, path)
    except FileExistsError:
        return False
    finally:
        private.unlink(missing_ok=True)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)  # the new name is durable too
    finally:
        os.close(fd)
    return True


def load_calibration(
    path: str | Path,
    *,
    kind: str,
    device: str,
    rig: str | None = None,
    max_age_days: float | None = None,
    now_utc: dt.datetime | None = None,
) -> CalibrationFile:
    """Load and check a calibration file of ``kind`` for ``device``."""
    path = Path(path)
    where = str(path)
    try:
        data = json.loads(path.read_text(), parse_constant=lambda c: math.nan)
    except FileNotFoundError:
        raise CalibrationError(f"{where}: no calibration file; run `pbhw calibrate` for {device}") from None
    except json.JSONDecodeError as exc:
        raise CalibrationError(f"{where}: not valid JSON: {exc}") from exc
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CalibrationError(f"{where}: not a {FORMAT} file")
    _check_keys(data, FILE_KEYS, where)
    version = _require(data, "format_version", int, where)
    if version != FORMAT_VERSION:
        raise CalibrationError(f"{where}: format version {version}, this pbhw reads {FORMAT_VERSION}")
    file_kind = _require(data, "kind", str, where)
    if file_kind not in KINDS:
        raise CalibrationError(f"{where}: unknown kind {file_kind!r}; valid kinds: {list(KINDS)}")
    if file_kind != kind:
        raise CalibrationError(f"{where}: holds a {file_kind!r} calibration, expected {kind!r}")
    file_device = _require(data, "device", str, where)
    if file_device != device:
        raise CalibrationError(
            f"{where}: calibration of device {file_device!r}, not {device!r}; pass the file for {device}"
        )
    file_rig = _require(data, "rig", str, where)
    if rig is not None and file_rig != rig:
        raise CalibrationError(f"{where}: calibrated on rig {file_rig!r}, this is rig {rig!r}")
    created = _require(data, "created_utc", str, where)
    try:
        created_at = dt.datetime.strptime(created, "%Y-%m-%dT%H:%M:%SZ").replace(tzinfo=dt.UTC)
    except ValueError as exc:
        raise CalibrationError(f"{where}: created_utc {created!r} is not YYYY-MM-DDTHH:MM:SSZ") from exc
    if max_age_days is not None:
        age = ((now_utc or dt.datetime.now(dt.UTC)) - created_at).total_seconds() / 86400.0
        if age > max_age_days:
            raise CalibrationError(
                f"{where}: calibration is {age:.1f} days old (limit {max_age_days}); recalibrate {device}"
            )
    source = _require(data, "source", dict, where)
    quality = _require(data, "quality", dict, where)
    _check_finite_tree(source, f"{where}: source")
    _check_finite_tree(quality, f"{where}: quality")
    return CalibrationFile(
        kind=file_kind,
        device=file_device,
        rig=file_rig,
        values=_require(data, "values", dict, where),
        method=_require(data, "method", str, where),
        created_utc=created,
        software_version=_require(data, "software_version", str, where),
        source=source,
        quality=quality,
    )


@dataclass(frozen=True)
class CameraCalibration:
    """A camera's intrinsics and its pose.

    Attributes:
        intrinsics: Pinhole model at the calibrated image size.
        mount: ``"flange"`` (the camera moves with the arm; ``T_mount_optical`` is
            T_flange_optical, the hand-eye result) or ``"base"`` (fixed camera;
            T_base_optical, the extrinsics).
        T_mount_optical: Pose of the OpenCV optical frame in the mount frame (4, 4), [m].
    """

    intrinsics: CameraIntrinsics
    mount: str
    T_mount_optical: FloatArray

    def to_values(self) -> dict[str, Any]:
        k = self.intrinsics
        return {
            "width_px": k.width_px,
            "height_px": k.height_px,
            "K_px": k.K.tolist(),
            "dist": k.dist.tolist(),
            "mount": self.mount,
            "T_mount_optical_m": self.T_mount_optical.tolist(),
        }


def camera_intrinsics_from_values(
    v: dict[str, Any],
    where: str,
    *,
    width_px: int | None = None,
    height_px: int | None = None,
    allowed_keys: tuple[str, ...] = CAMERA_INTRINSICS_KEYS + CAMERA_MOUNT_KEYS,
) -> CameraIntrinsics:
    """The intrinsics in a camera file's ``values``, checked: no unknown key, the image size
    (an integer in :data:`IMAGE_SIZE_PX`, equal to ``width_px`` x ``height_px`` when given), K_px
    a camera matrix with fx, fy for a field of view of 1 to 170 deg and the principal point in
    the image, ``dist`` the 5 coefficients (k1, k2, p1, p2, k3) within the distortion bounds."""
    _check_keys(v, allowed_keys, where, "values")
    w = _require_int(v, "width_px", where, *IMAGE_SIZE_PX, "px")
    h = _require_int(v, "height_px", where, *IMAGE_SIZE_PX, "px")
    if (width_px is not None and w != width_px) or (height_px is not None and h != height_px):
        raise CalibrationError(
            f"{where}: calibrated at {w}x{h} px but the camera is configured for {width_px}x{height_px} px; "
            "recalibrate at this size or configure the camera to match"
        )
    K = _require_array(v, "K_px", (3, 3), where)
    if not (K[2, 2] == 1.0 and K[1, 0] == K[2, 0] == K[2, 1] == 0.0):
        raise CalibrationError(f"{where}: K_px: not a camera matrix (last row 0 0 1, K[1][0] = 0)")
    lo, hi = FOCAL_PER_IMAGE_SIZE
    for name, f, size in (("fx", K[0, 0], w), ("fy", K[1, 1], h)):
        if not lo * size <= f <= hi * size:
            raise CalibrationError(
                f"{where}: K_px: {name} = {f:g} px outside [{lo * size:.0f}, {hi * size:.0f}] px "
                f"(a field of view of 1 to 170 deg at {w}x{h} px)"
            )
    for name, c, size in (("cx", K[0, 2], w), ("cy", K[1, 2], h)):
        if not 0.0 <= c <= size:
            raise CalibrationError(f"{where}: K_px: {name} = {c:g} px outside the image [0, {size}] px")
    if abs(K[0, 1]) > K[0, 0]:
        raise CalibrationError(f"{where}: K_px: skew {K[0, 1]:g} px beyond fx = {K[0, 0]:g} px")
    if "dist" not in v:
        raise CalibrationError(f"{where}: missing key 'dist'")
    dist = np.asarray(v["dist"], dtype=object)
    if dist.shape != (5,):
        raise CalibrationError(f"{where}: dist: expected 5 values (k1, k2, p1, p2, k3), got shape {dist.shape}")
    dist = finite_array(v["dist"], (5,), f"{where}: dist")
    for i, name in enumerate(("k1", "k2", "p1", "p2", "k3")):
        bound = TANGENTIAL_DISTORTION_MAX if name.startswith("p") else RADIAL_DISTORTION_MAX
        if abs(dist[i]) > bound:
            raise CalibrationError(f"{where}: dist: {name} = {dist[i]:g} outside [{-bound:g}, {bound:g}]")
    return CameraIntrinsics(w, h, K, dist)


def camera_from_file(
    calib: CalibrationFile, *, width_px: int | None = None, height_px: int | None = None
) -> CameraCalibration:
    """The camera calibration in ``calib``, checked (:func:`camera_intrinsics_from_values`, a
    proper rigid mount pose within :data:`MOUNT_DISTANCE_MAX_M`, and the image size the rig's
    camera is configured for)."""
    if calib.kind != "camera":
        raise CalibrationError(f"{calib.device}: a {calib.kind!r} file is not a camera calibration")
    v, where = calib.values, f"{calib.device} calibration"
    intrinsics = camera_intrinsics_from_values(v, where, width_px=width_px, height_px=height_px)
    mount = _require(v, "mount", str, where)
    if mount not in ("flange", "base"):
        raise CalibrationError(f"{where}: mount {mount!r} must be 'flange' or 'base'")
    T = _require_array(v, "T_mount_optical_m", (4, 4), where)
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or abs(np.linalg.det(R) - 1.0) > 1e-6 or np.any(T[3] != [0, 0, 0, 1]):
        raise CalibrationError(f"{where}: T_mount_optical_m is not a rigid transform")
    distance_m = float(np.linalg.norm(T[:3, 3]))
    if distance_m > MOUNT_DISTANCE_MAX_M:
        raise CalibrationError(
            f"{where}: T_mount_optical_m: the camera is {distance_m:.1f} m from its mount; "
            f"at most {MOUNT_DISTANCE_MAX_M:g} m"
        )
    return CameraCalibration(intrinsics, mount, T)


def calibration_path(directory: str | Path, device: str) -> Path:
    """Where the calibration of ``device`` lives in ``directory``: ``<device>.json``."""
    return Path(directory) / f"{device}.json"
