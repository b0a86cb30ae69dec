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

Loading checks the schema, units (in the key names), finiteness, shapes and that the device,
kind, rig and image size match what the caller expects; a stale file (older than
``max_age_days``) or a mismatch is a :class:`~pbhw.errors.CalibrationError` that says what to
do, never a silent fallback. Files are written atomically (temporary name, fsync, rename).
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


def _require(data: dict[str, Any], key: str, kind: type | tuple[type, ...], where: str) -> Any:
    if key not in data:
        raise CalibrationError(f"{where}: missing key {key!r}")
    value = data[key]
    if not isinstance(value, kind):
        raise CalibrationError(f"{where}: {key!r} must be {kind}, got {type(value).__name__}")
    return value


def finite_array(value: Any, shape: tuple[int, ...], where: str) -> FloatArray:
    """``value`` as a float array of ``shape``; CalibrationError if wrong shape or not finite."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{where}: not numeric: {exc}") from exc
    if arr.shape != shape:
        raise CalibrationError(f"{where}: expected shape {shape}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise CalibrationError(f"{where}: contains NaN or Inf; recalibrate (pbhw calibrate ...)")
    return arr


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
    return CalibrationFile(
        kind=file_kind,
        device=file_device,
        rig=file_rig,
        values=_require(data, "values", dict, where),
        method=_require(data, "method", str, where),
        created_utc=created,
        software_version=_require(data, "software_version", str, where),
        source=_require(data, "source", dict, where),
        quality=_require(data, "quality", dict, where),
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


def camera_from_file(
    calib: CalibrationFile, *, width_px: int | None = None, height_px: int | None = None
) -> CameraCalibration:
    """The camera calibration in ``calib``, checked (shapes, finiteness, a proper rotation,
    and the image size the rig's camera is configured for)."""
    if calib.kind != "camera":
        raise CalibrationError(f"{calib.device}: a {calib.kind!r} file is not a camera calibration")
    v, where = calib.values, f"{calib.device} calibration"
    w = _require(v, "width_px", int, where)
    h = _require(v, "height_px", int, where)
    if (width_px is not None and w != width_px) or (height_px is not None and h != height_px):
        raise CalibrationError(
            f"{where}: calibrated at {w}x{h} px but the camera is configured for {width_px}x{height_px} px; "
            "recalibrate at this size or configure the camera to match"
        )
    K = finite_array(v.get("K_px"), (3, 3), f"{where}: K_px")
    if not (K[0, 0] > 0 and K[1, 1] > 0 and K[2, 2] == 1.0 and K[1, 0] == K[2, 0] == K[2, 1] == 0.0):
        raise CalibrationError(f"{where}: K_px is not a camera matrix (fx, fy > 0, last row 0 0 1)")
    dist = finite_array(v.get("dist"), (5,), f"{where}: dist")
    mount = _require(v, "mount", str, where)
    if mount not in ("flange", "base"):
        raise CalibrationError(f"{where}: mount {mount!r} must be 'flange' or 'base'")
    T = finite_array(v.get("T_mount_optical_m"), (4, 4), f"{where}: T_mount_optical_m")
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or abs(np.linalg.det(R) - 1.0) > 1e-6 or np.any(T[3] != [0, 0, 0, 1]):
        raise CalibrationError(f"{where}: T_mount_optical_m is not a rigid transform")
    return CameraCalibration(CameraIntrinsics(w, h, K, dist), mount, T)
