"""The fixed RGB-D camera (Azure Kinect) behind :class:`pbhw.interfaces.RgbdCamera`.

Two sources, one frame pipeline: :class:`K4aPlaybackCamera` replays a K4A recording (``.mkv``)
with no SDK (:class:`K4aRecording` reads the Matroska container: MJPG colour, raw 16-bit depth,
the factory calibration); :class:`AzureKinectCamera` drives a device through pyk4a in a helper
process (:data:`HELPER_SOURCE`; pyk4a-bundle needs NumPy 1, so another interpreter).

``time`` is the device timestamp (centre of exposure) [s]; ``host_time`` the rig's clock on
arrival. ``intrinsics`` is the colour camera from the factory calibration
(:class:`K4aCalibration`), its rational distortion fitted by the 5-coefficient model
(``fit_error_px``); ``depth_m`` is registered to the colour image
(:class:`DepthRegistration`), along the colour camera's axis [m], 0 where unknown. In full:
docs/drivers.md.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import struct
import subprocess
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, BinaryIO

import cv2
import numpy as np
from numpy.typing import NDArray

from pbhw.clock import Clock
from pbhw.drivers.uvc_camera import STALE_AFTER_PERIODS, Grab, StreamingCamera
from pbhw.errors import CalibrationError, DeviceDisconnectedError, DeviceError, InvalidCommandError, StaleDataError
from pbhw.interfaces import ExposureSettings, RgbdCamera, requires_connection
from pbhw.samples import CameraIntrinsics, FloatArray, Health, RgbdSample

log = logging.getLogger(__name__)

# (calibration image size [px], crop offset [px], output size [px]) of each K4A mode: the
# colour sensor is 4096x3072 (16:9 modes crop 384 rows top and bottom), the depth sensor
# 1024x1024 (2x2-binned modes are 512x512).
COLOR_MODES: dict[str, tuple[tuple[int, int], tuple[int, int], tuple[int, int]]] = {
    "720p": ((4096, 3072), (0, 384), (1280, 720)),
    "1080p": ((4096, 3072), (0, 384), (1920, 1080)),
    "1440p": ((4096, 3072), (0, 384), (2560, 1440)),
    "2160p": ((4096, 3072), (0, 384), (3840, 2160)),
    "1536p": ((4096, 3072), (0, 0), (2048, 1536)),
    "3072p": ((4096, 3072), (0, 0), (4096, 3072)),
}
DEPTH_MODES: dict[str, tuple[tuple[int, int], tuple[int, int], tuple[int, int]]] = {
    "NFOV_UNBINNED": ((1024, 1024), (192, 180), (640, 576)),
    "NFOV_2X2BINNED": ((512, 512), (96, 90), (320, 288)),
    "WFOV_UNBINNED": ((1024, 1024), (0, 0), (1024, 1024)),
    "WFOV_2X2BINNED": ((512, 512), (0, 0), (512, 512)),
}
K4A_MODE_NAMES = {"MJPG_720P": "720p", "MJPG_1080P": "1080p", "MJPG_1440P": "1440p", "MJPG_2160P": "2160p",
                  "MJPG_1536P": "1536p", "MJPG_3072P": "3072p"}  # fmt: skip
DEPTH_UNIT_M = 1e-3  # K4A depth is in millimetres


# -- factory calibration ----------------------------------------------------------------------
@dataclass(frozen=True)
class K4aCameraModel:
    """One K4A camera at one mode: pinhole ``K`` [px], the 8 rational distortion coefficients
    (OpenCV order), the 5-coefficient fit to them and its worst error over the image [px]."""

    width_px: int
    height_px: int
    K: FloatArray
    dist_rational: FloatArray
    dist5: FloatArray
    fit_error_px: float

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return CameraIntrinsics(self.width_px, self.height_px, self.K.copy(), self.dist5.copy())


def fit_dist5(K: FloatArray, dist8: FloatArray, width_px: int, height_px: int) -> tuple[FloatArray, float]:
    """Least-squares (k1, k2, p1, p2, k3) reproducing the rational model ``dist8`` on a grid of
    the image, and the worst pixel error of the fit there. The model is linear in the
    coefficients once the undistorted normalised points are known."""
    us, vs = np.meshgrid(np.linspace(0, width_px - 1, 48), np.linspace(0, height_px - 1, 36))
    px = np.column_stack((us.ravel(), vs.ravel())).astype(np.float64)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    xy = cv2.undistortPoints(px.reshape(-1, 1, 2), K, dist8, None, None, None, crit).reshape(-1, 2)
    x, y = xy[:, 0], xy[:, 1]
    xd = (px[:, 0] - K[0, 2]) / K[0, 0]
    yd = (px[:, 1] - K[1, 2]) / K[1, 1]
    r2 = x * x + y * y
    # xd - x = x (k1 r2 + k2 r4 + k3 r6) + 2 p1 x y + p2 (r2 + 2 x^2), yd - y likewise.
    ax = np.column_stack((x * r2, x * r2**2, 2 * x * y, r2 + 2 * x * x, x * r2**3))
    ay = np.column_stack((y * r2, y * r2**2, r2 + 2 * y * y, 2 * x * y, y * r2**3))
    coef, *_ = np.linalg.lstsq(np.vstack((ax, ay)), np.concatenate((xd - x, yd - y)), rcond=None)
    proj, _ = cv2.projectPoints(np.column_stack((x, y, np.ones_like(x))), np.zeros(3), np.zeros(3), K, coef)
    err = float(np.max(np.linalg.norm(proj.reshape(-1, 2) - px, axis=1)))
    return coef, err


def _camera_model(
    cam: dict[str, Any], mode: tuple[tuple[int, int], tuple[int, int], tuple[int, int]]
) -> K4aCameraModel:
    (cw, ch), (ox, oy), (w, h) = mode
    intr = cam["Intrinsics"]
    p = [float(v) for v in intr["ModelParameters"]]
    model = intr["ModelType"]
    if model not in ("CALIBRATION_LensDistortionModelBrownConrady", "CALIBRATION_LensDistortionModelRational6KT"):
        raise CalibrationError(f"K4A calibration: lens model {model!r} is not supported")
    if len(p) < 14:
        raise CalibrationError(f"K4A calibration: {len(p)} model parameters, expected 14")
    cx, cy, fx, fy, k1, k2, k3, k4, k5, k6, codx, cody, p2, p1 = p[:14]
    if codx or cody:
        raise CalibrationError(f"K4A calibration: a centre of distortion ({codx}, {cody}) is not representable")
    scale = w / (cw - 2 * ox)
    K = np.array(
        [[fx * cw * scale, 0.0, (cx * cw - ox) * scale - 0.5], [0.0, fy * ch * scale, (cy * ch - oy) * scale - 0.5],
         [0.0, 0.0, 1.0]]
    )  # fmt: skip
    dist8 = np.array([k1, k2, p1, p2, k3, k4, k5, k6])
    dist5, err = fit_dist5(K, dist8, w, h)
    return K4aCameraModel(w, h, K, dist8, dist5, err)


@dataclass(frozen=True)
class K4aCalibration:
    """The factory calibration of one device at one colour and depth mode.

    Attributes:
        color, depth: The two cameras' models.
        T_color_depth: Pose (4, 4) of the depth camera in the colour camera: ``p_color =
            T_color_depth @ p_depth`` [m] (K4A's depth-to-colour extrinsics).
        raw_json: The calibration as the device gave it.
    """

    color: K4aCameraModel
    depth: K4aCameraModel
    T_color_depth: FloatArray
    raw_json: str = field(repr=False)

    @classmethod
    def from_json(cls, text: str, color_resolution: str = "720p", depth_mode: str = "NFOV_UNBINNED") -> K4aCalibration:
        """Parse a K4A ``calibration.json`` (CalibrationError for anything unexpected)."""
        if color_resolution not in COLOR_MODES:
            raise CalibrationError(f"colour resolution {color_resolution!r} is not one of {list(COLOR_MODES)}")
        if depth_mode not in DEPTH_MODES:
            raise CalibrationError(f"depth mode {depth_mode!r} is not one of {list(DEPTH_MODES)}")
        try:
            cams = {c["Purpose"]: c for c in json.loads(text)["CalibrationInformation"]["Cameras"]}
            depth_cam, color_cam = cams["CALIBRATION_CameraPurposeDepth"], cams["CALIBRATION_CameraPurposePhotoVideo"]
            R = np.array(color_cam["Rt"]["Rotation"], dtype=float).reshape(3, 3)
            t = np.array(color_cam["Rt"]["Translation"], dtype=float)
            if np.abs(np.array(depth_cam["Rt"]["Rotation"], dtype=float) - np.eye(3).ravel()).max() > 1e-9:
                raise CalibrationError("K4A calibration: the depth camera is not the reference frame")
            color = _camera_model(color_cam, COLOR_MODES[color_resolution])
            depth = _camera_model(depth_cam, DEPTH_MODES[depth_mode])
        except (KeyError, TypeError, ValueError, json.JSONDecodeError) as exc:
            raise CalibrationError(f"K4A calibration: not a valid calibration.json ({exc!r})") from exc
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        return cls(color, depth, T, text)


class DepthRegistration:
    """Depth (depth camera, [mm] uint16) to depth in the colour camera's geometry ([m] float32);
    see the module docstring. The depth pixels' rays are computed once; per frame the work is
    elementwise float32 arithmetic (no BLAS: a threaded matmul stalls on a loaded machine)."""

    def __init__(self, calib: K4aCalibration) -> None:
        d, c = calib.depth, calib.color
        us, vs = np.meshgrid(np.arange(d.width_px, dtype=np.float64), np.arange(d.height_px, dtype=np.float64))
        px = np.column_stack((us.ravel(), vs.ravel())).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
        rays = cv2.undistortPoints(px, d.K, d.dist_rational, None, None, None, crit).reshape(-1, 2)
        self._ray_x = np.ascontiguousarray(rays[:, 0], dtype=np.float32)
        self._ray_y = np.ascontiguousarray(rays[:, 1], dtype=np.float32)
        self._T = calib.T_color_depth
        self._color = c
        self.shape = (d.height_px, d.width_px)

    def points_color_m(self, depth_mm: NDArray[np.uint16]) -> tuple[NDArray[np.float32], NDArray[np.intp]]:
        """3-D points [m] (N, 3) in the colour camera of the valid depth pixels, and their flat
        indices in the depth image."""
        if depth_mm.shape != self.shape:
            raise DeviceError(f"depth image is {depth_mm.shape}, the calibration's depth mode is {self.shape}")
        flat = depth_mm.ravel()
        idx = np.flatnonzero(flat)
        z = flat[idx].astype(np.float32) * np.float32(DEPTH_UNIT_M)
        x, y = self._ray_x[idx] * z, self._ray_y[idx] * z
        R, t = self._T[:3, :3].astype(np.float32), self._T[:3, 3].astype(np.float32)
        out = np.empty((idx.size, 3), np.float32)
        for i in range(3):
            out[:, i] = R[i, 0] * x + R[i, 1] * y + R[i, 2] * z + t[i]
        return out, idx

    def project_px(self, p_color_m: NDArray[np.floating]) -> NDArray[np.float32]:
        """Colour pixels (N, 2) of colour-camera points (N, 3) [m] with z > 0, with the rational
        model (the formula of ``cv2.projectPoints`` with 8 coefficients)."""
        K, (k1, k2, p1, p2, k3, k4, k5, k6) = self._color.K, (np.float32(v) for v in self._color.dist_rational)
        inv_z = np.float32(1.0) / p_color_m[:, 2]
        x, y = p_color_m[:, 0] * inv_z, p_color_m[:, 1] * inv_z
        xx, yy, xy = x * x, y * y, x * y
        r2 = xx + yy
        radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        xd = x * radial + 2 * p1 * xy + p2 * (r2 + 2 * xx)
        yd = y * radial + p1 * (r2 + 2 * yy) + 2 * p2 * xy
        return np.column_stack(
            (np.float32(K[0, 0]) * xd + np.float32(K[0, 2]), np.float32(K[1, 1]) * yd + np.float32(K[1, 2]))
        )

    def __call__(self, depth_mm: NDArray[np.uint16]) -> NDArray[np.float32]:
        p, _ = self.points_color_m(depth_mm)
        p = p[p[:, 2] > 0]
        uv = self.project_px(p)
        w, h = self._color.width_px, self._color.height_px
        # Nearest point per pixel whose centre is the top-left of its 2x2 footprint, in a buffer
        # padded by one pixel up and left; then the footprint as a 2x2 minimum of that buffer.
        u0 = np.floor(uv[:, 0]).astype(np.intp) + 1
        v0 = np.floor(uv[:, 1]).astype(np.intp) + 1
        ok = (u0 >= 0) & (u0 <= w) & (v0 >= 0) & (v0 <= h)
        flat = np.full((h + 1) * (w + 1), np.inf, dtype=np.float32)
        np.minimum.at(flat, v0[ok] * (w + 1) + u0[ok], p[ok, 2])
        nearest = flat.reshape(h + 1, w + 1)
        out = np.minimum(np.minimum(nearest[1:, 1:], nearest[1:, :-1]), np.minimum(nearest[:-1, 1:], nearest[:-1, :-1]))
        out[np.isinf(out)] = 0.0
        return out


# -- the recording ----------------------------------------------------------------------------
_EBML, _SEGMENT, _CLUSTER, _TRACKS, _TRACK_ENTRY = 0x1A45DFA3, 0x18538067, 0x1F43B675, 0x1654AE6B, 0xAE
_TAGS, _TAG, _SIMPLE_TAG, _ATTACHMENTS, _ATTACHED_FILE = 0x1254C367, 0x7373, 0x67C8, 0x1941A469, 0x61A7
_INFO, _TIMESTAMP_SCALE, _TIMESTAMP, _SIMPLE_BLOCK, _BLOCK_GROUP, _BLOCK = 0x1549A966, 0x2AD7B1, 0xE7, 0xA3, 0xA0, 0xA1
_TRACK_NUMBER, _TRACK_UID, _CODEC_ID, _CODEC_PRIVATE, _NAME, _DEFAULT_DURATION = (
    0xD7,
    0x73C5,
    0x86,
    0x63A2,
    0x536E,
    0x23E383,
)
_VIDEO, _PIXEL_WIDTH, _PIXEL_HEIGHT = 0xE0, 0xB0, 0xBA
_TAG_NAME, _TAG_STRING, _FILE_NAME, _FILE_DATA = 0x45A3, 0x4487, 0x466E, 0x465C


def _read_vint(fh: BinaryIO, keep_marker: bool) -> tuple[int, int]:
    first = fh.read(1)
    if not first:
        raise EOFError
    b = first[0]
    n = 1
    while n <= 8 and not b & (0x80 >> (n - 1)):
        n += 1
    if n > 8:
        raise DeviceError(f"recording: invalid EBML variable-size integer at byte {fh.tell() - 1}")
    value = b if keep_marker else b & (0xFF >> n)
    rest = fh.read(n - 1)
    if len(rest) != n - 1:
        raise EOFError
    for x in rest:
        value = (value << 8) | x
    return value, n


def _element(fh: BinaryIO) -> tuple[int, int | None]:
    """The next element's id and data size (None: unknown size)."""
    eid, _ = _read_vint(fh, keep_marker=True)
    size, n = _read_vint(fh, keep_marker=False)
    return eid, None if size == (1 << (7 * n)) - 1 else size


def _uint(data: bytes) -> int:
    return int.from_bytes(data, "big")


@dataclass
class K4aTrack:
    """A video track of the recording: its number, name, FOURCC and image size."""

    number: int
    uid: int
    name: str
    fourcc: str
    width_px: int
    height_px: int
    frame_period_s: float


@dataclass(frozen=True)
class K4aCapture:
    """One capture: device time [s], MJPG colour bytes, raw depth [mm] (None if absent)."""

    time_s: float
    color_jpeg: bytes | None
    depth_mm: NDArray[np.uint16] | None


class K4aRecording:
    """A K4A Matroska recording (``k4arecorder``'s layout): tracks, tags, the factory calibration,
    and its captures in order. Only what K4A writes is supported (no lacing)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise DeviceError(f"no K4A recording at {self.path}")
        self.tracks: dict[str, K4aTrack] = {}
        self.tags: dict[str, str] = {}
        self.attachments: dict[str, bytes] = {}
        self.timestamp_scale_ns = 1_000_000
        with self.path.open("rb") as fh:
            try:
                eid, size = _element(fh)
                if eid != _EBML:
                    raise DeviceError(f"{self.path} is not a Matroska file")
                fh.seek(size or 0, os.SEEK_CUR)
                eid, size = _element(fh)
                if eid != _SEGMENT:
                    raise DeviceError(f"{self.path}: no Matroska segment")
                self._segment_start = fh.tell()
                self._segment_end = self._segment_start + size if size is not None else self.path.stat().st_size
                self._first_cluster = self._read_header(fh)
            except EOFError:
                raise DeviceError(f"{self.path}: truncated recording") from None
        self.start_offset_s = int(self.tags.get("K4A_START_OFFSET_NS", "0")) * 1e-9
        for key in ("COLOR", "DEPTH"):
            if key not in self.tracks:
                raise DeviceError(f"{self.path}: no {key} track (tracks: {sorted(self.tracks)})")
        if self.tracks["DEPTH"].fourcc != "b16g":
            raise DeviceError(f"{self.path}: depth track FOURCC {self.tracks['DEPTH'].fourcc!r}, expected 'b16g'")
        if self.tracks["COLOR"].fourcc != "MJPG":
            raise DeviceError(f"{self.path}: colour FOURCC {self.tracks['COLOR'].fourcc!r}; only MJPG is supported")

    @property
    def calibration_json(self) -> str:
        name = self.tags.get("K4A_CALIBRATION_FILE", "calibration.json")
        if name not in self.attachments:
            raise CalibrationError(f"{self.path}: no attached {name}")
        return self.attachments[name].decode()

    @property
    def color_resolution(self) -> str:
        mode = self.tags.get("K4A_COLOR_MODE", "")
        if mode not in K4A_MODE_NAMES:
            raise DeviceError(f"{self.path}: colour mode {mode!r} is not an MJPG mode {sorted(K4A_MODE_NAMES)}")
        return K4A_MODE_NAMES[mode]

    @property
    def depth_mode(self) -> str:
        return self.tags.get("K4A_DEPTH_MODE", "")

    def _children(self, fh: BinaryIO, end: int) -> Iterator[tuple[int, int, int, int]]:
        """(id, header start, data start, data size) of the elements up to ``end``, leaving fh
        after each."""
        while fh.tell() < end:
            head = fh.tell()
            eid, size = _element(fh)
            start = fh.tell()
            if size is None:
                size = end - start
            yield eid, head, start, size
            fh.seek(start + size)

    def _read_header(self, fh: BinaryIO) -> int | None:
        """Parse everything before the first cluster; its position (None if none)."""
        for eid, head, _start, size in self._children(fh, self._segment_end):
            if eid == _CLUSTER:
                return head
            body = fh.read(size)
            if eid == _INFO:
                for cid, data in _flat(body):
                    if cid == _TIMESTAMP_SCALE:
                        self.timestamp_scale_ns = _uint(data)
            elif eid == _TRACKS:
                for cid, data in _flat(body):
                    if cid == _TRACK_ENTRY:
                        self._add_track(data)
            elif eid == _TAGS:
                for cid, tag in _flat(body):
                    if cid == _TAG:
                        for sid, simple in _flat(tag):
                            if sid == _SIMPLE_TAG:
                                fields = dict(_flat(simple))
                                if _TAG_NAME in fields:
                                    self.tags[fields[_TAG_NAME].decode()] = fields.get(_TAG_STRING, b"").decode()
            elif eid == _ATTACHMENTS:
                for cid, att in _flat(body):
                    if cid == _ATTACHED_FILE:
                        fields = dict(_flat(att))
                        self.attachments[fields[_FILE_NAME].decode()] = fields.get(_FILE_DATA, b"")
        return None

    def _add_track(self, entry: bytes) -> None:
        f = dict(_flat(entry))
        name = f.get(_NAME, b"").decode()
        if f.get(_CODEC_ID, b"").decode() != "V_MS/VFW/FOURCC":
            return
        private = f.get(_CODEC_PRIVATE, b"")
        fourcc = private[16:20].decode("ascii", "replace") if len(private) >= 20 else ""
        video = dict(_flat(f.get(_VIDEO, b"")))
        self.tracks[name] = K4aTrack(
            number=_uint(f[_TRACK_NUMBER]),
            uid=_uint(f.get(_TRACK_UID, b"\0")),
            name=name,
            fourcc=fourcc,
            width_px=_uint(video.get(_PIXEL_WIDTH, b"\0")),
            height_px=_uint(video.get(_PIXEL_HEIGHT, b"\0")),
            frame_period_s=_uint(f.get(_DEFAULT_DURATION, b"\0")) * 1e-9,
        )

    def captures(self) -> Iterator[K4aCapture]:
        """The captures in order (colour and depth blocks of one cluster within half a frame
        period of each other form one capture)."""
        if self._first_cluster is None:
            return
        color_no, depth_no = self.tracks["COLOR"].number, self.tracks["DEPTH"].number
        depth = self.tracks["DEPTH"]
        half_period = 0.5 * (self.tracks["COLOR"].frame_period_s or 0.2)
        scale = self.timestamp_scale_ns * 1e-9
        with self.path.open("rb") as fh:
            fh.seek(self._first_cluster)
            for eid, _head, _start, size in self._children(fh, self._segment_end):
                if eid != _CLUSTER:
                    continue
                blocks: list[tuple[float, int, bytes]] = []
                cluster_ts = 0
                for cid, data in _flat(fh.read(size)):
                    if cid == _TIMESTAMP:
                        cluster_ts = _uint(data)
                    elif cid in (_SIMPLE_BLOCK, _BLOCK_GROUP):
                        block = data if cid == _SIMPLE_BLOCK else dict(_flat(data)).get(_BLOCK, b"")
                        track, rel_ts, payload = _parse_block(block)
                        if track in (color_no, depth_no):
                            t = (cluster_ts + rel_ts) * scale + self.start_offset_s
                            blocks.append((t, track, payload))
                yield from _group(blocks, color_no, depth, half_period)


def _flat(body: bytes) -> Iterator[tuple[int, bytes]]:
    """(id, data) of the elements laid out in ``body`` (one level)."""
    fh = io.BytesIO(body)
    while fh.tell() < len(body):
        eid, size = _element(fh)
        yield eid, fh.read(size if size is not None else len(body) - fh.tell())


def _parse_block(block: bytes) -> tuple[int, int, bytes]:
    """(track number, timestamp relative to the cluster, frame data) of a (Simple)Block."""
    fh = io.BytesIO(block)
    track, _ = _read_vint(fh, keep_marker=False)
    pos = fh.tell()
    rel_ts = struct.unpack(">h", block[pos : pos + 2])[0]
    flags = block[pos + 2]
    if flags & 0x06:
        raise DeviceError("recording: laced blocks are not written by K4A and not supported")
    return track, rel_ts, block[pos + 3 :]


def _group(
    blocks: list[tuple[float, int, bytes]], color_no: int, depth: K4aTrack, half_period: float
) -> Iterator[K4aCapture]:
    blocks.sort(key=lambda b: b[0])
    i = 0
    while i < len(blocks):
        t0 = blocks[i][0]
        color = depth_mm = None
        while i < len(blocks) and blocks[i][0] - t0 < half_period:
            _, track, payload = blocks[i]
            if track == color_no:
                color = payload
            else:
                depth_mm = np.frombuffer(payload, dtype=">u2").reshape(depth.height_px, depth.width_px)
            i += 1
        yield K4aCapture(t0, color, depth_mm)


# -- the cameras ------------------------------------------------------------------------------
def decode_jpeg_rgb(data: bytes) -> NDArray[np.uint8] | None:
    """An MJPG frame as RGB (H, W, 3), or None when it does not decode."""
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return None if bgr is None else np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)


class _K4aCamera(StreamingCamera, RgbdCamera):
    """What both K4A sources share: the calibration, registration and the RGB-D samples."""

    def __init__(self, name: str, rate_Hz: float, exposure: ExposureSettings, clock: Clock | None) -> None:
        StreamingCamera.__init__(self, name, 1.0 / rate_Hz, exposure, clock)
        self._calib: K4aCalibration | None = None
        self._registration: DepthRegistration | None = None

    @property
    def calibration(self) -> K4aCalibration:
        if self._calib is None:
            raise CalibrationError(f"{self.name}: the factory calibration is read on connect(); connect first")
        return self._calib

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self.calibration.color.intrinsics

    def _set_calibration(self, calib: K4aCalibration) -> None:
        self._calib = calib
        self._registration = DepthRegistration(calib)

    def _frame(
        self, time_s: float, color: bytes | None, depth_mm: NDArray[np.uint16] | None, exposure_s: float | None
    ) -> Grab | None:
        """A capture as a frame; None (dropped) if the colour is missing or corrupt."""
        rgb = None if color is None else decode_jpeg_rgb(color)
        c = self.calibration.color
        if rgb is None or rgb.shape != (c.height_px, c.width_px, 3):
            return None
        depth_m = None
        if depth_mm is not None and self._registration is not None:
            depth_m = self._registration(depth_mm)
        else:
            depth_m = np.zeros((c.height_px, c.width_px), np.float32)
        return Grab(rgb=rgb, time_s=time_s, depth_m=depth_m, exposure_s=exposure_s)

    def wait_rgbd(self, after_seq: int = -1, timeout_s: float = 1.0) -> RgbdSample:
        """Block until an RGB-D frame newer than ``after_seq`` arrived (for tools and tests);
        StaleDataError if none came within ``timeout_s`` [s]."""
        sample = self._wait(after_seq, timeout_s, rgbd=True)
        assert isinstance(sample, RgbdSample)
        return sample

    @requires_connection
    def latest_rgbd(self) -> RgbdSample | None:
        self._check_link()
        return self._latest_rgbd

    @requires_connection
    def read_rgbd(self, max_age_s: float | None = None) -> RgbdSample:
        return self._fresh(self._latest_rgbd, max_age_s)


class K4aPlaybackCamera(_K4aCamera):
    """A K4A recording replayed through the RGB-D camera interface, paced at its recorded
    rate (``speed`` times real time); ``loop`` replays it endlessly with device times going on
    increasing (each pass starts one frame period after the previous pass's last capture).

    Exposure cannot change a recording: ``lock_exposure`` records the settings (``exposure()``
    reports them, with ``locked``) and ``health().detail`` says they are not applied. A
    recording has no exposure time per frame: samples carry ``exposure_s`` of the settings.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        rate_Hz: float | None = None,
        speed: float = 1.0,
        loop: bool = True,
        clock: Clock | None = None,
        name: str = "fixed_camera",
    ) -> None:
        self.recording = K4aRecording(path)
        period = self.recording.tracks["COLOR"].frame_period_s
        settings = ExposureSettings(exposure_s=0.0125, gain=1.0, white_balance_K=4500.0, locked=False)
        super().__init__(name, rate_Hz or (1.0 / period if period > 0 else 5.0), settings, clock)
        if not speed > 0:
            raise InvalidCommandError(f"{name}: speed must be > 0, got {speed}")
        self.speed = speed
        self.loop = loop
        self._iter: Iterator[K4aCapture] | None = None
        self._offset_s = 0.0
        self._last_time_s: float | None = None
        self._t0: tuple[float, float] | None = None  # (device time, host time) of the first frame
        self._ended = False

    def _open(self) -> None:
        if self._ended:
            raise DeviceDisconnectedError(f"{self.name}: end of the recording {self.recording.path}")
        if self._calib is None:
            rec = self.recording
            self._set_calibration(K4aCalibration.from_json(rec.calibration_json, rec.color_resolution, rec.depth_mode))
        self._iter = self.recording.captures()

    def _release(self) -> None:
        self._iter = None

    def _grab(self) -> Grab | None:
        if self._iter is None:
            raise DeviceDisconnectedError(f"{self.name}: the recording is not open")
        cap = next(self._iter, None)
        if cap is None:
            if not self.loop or self._last_time_s is None:
                self._ended = True
                raise DeviceDisconnectedError(f"{self.name}: end of the recording {self.recording.path}")
            first = next(self.recording.captures()).time_s
            self._offset_s = self._last_time_s + self.frame_period_s - first
            self._iter = self.recording.captures()
            cap = next(self._iter)
        t = cap.time_s + self._offset_s
        now = self.clock.now()
        if self._t0 is None:
            self._t0 = (t, now)
        due = self._t0[1] + (t - self._t0[0]) / self.speed
        if due > now:
            self._closing.wait(due - now)
        self._last_time_s = t
        return self._frame(t, cap.color_jpeg, cap.depth_mm, None)

    def _apply_exposure(self, settings: ExposureSettings) -> ExposureSettings:
        return settings

    def health(self) -> Health:
        h = StreamingCamera.health(self)
        if self._exposure.locked:
            return type(h)(
                h.connected, h.ok, h.detail + "; playback: exposure settings recorded, not applied", h.counters
            )
        return h


# -- the device, through pyk4a in a helper interpreter -----------------------------------------
HELPER_SOURCE = r"""
import json, os, struct, sys, threading
# libk4a logs to stdout: keep the real stdout for the protocol, send fd 1 to stderr.
out = os.fdopen(os.dup(1), "wb")
os.dup2(2, 1)
lock = threading.Lock()
def send(header, *payloads):
    h = json.dumps(header).encode()
    with lock:
        out.write(struct.pack("<I", len(h)) + h)
        for p in payloads:
            out.write(p)
        out.flush()
args = json.loads(sys.argv[1])
try:
    import numpy as np
    import pyk4a
    from pyk4a import PyK4A, PyK4APlayback, Config, ColorResolution, DepthMode, FPS, ImageFormat
except Exception as exc:
    send({"type": "error", "what": "import", "message": repr(exc), "python": sys.executable})
    sys.exit(2)
try:
    if args.get("playback"):
        dev = PyK4APlayback(args["playback"]); dev.open(); calib_json = dev.calibration_raw; serial = "playback"
        read = dev.get_next_capture
    else:
        fps = {5: FPS.FPS_5, 15: FPS.FPS_15, 30: FPS.FPS_30}[args["fps"]]
        cfg = Config(color_resolution=getattr(ColorResolution, "RES_" + args["color"].upper()),
                     color_format=ImageFormat.COLOR_MJPG, depth_mode=getattr(DepthMode, args["depth"]),
                     camera_fps=fps, synchronized_images_only=True)
        kw = {}
        if pyk4a.connected_device_count() == 0:
            raise RuntimeError("libk4a sees no Azure Kinect (check its USB 3 cable and power supply)")
        if args.get("serial"):
            ids = {}
            for i in range(pyk4a.connected_device_count()):
                probe = PyK4A(device_id=i); probe.open(); ids[probe.serial] = i; probe.close()
            if args["serial"] not in ids:
                raise RuntimeError("no Azure Kinect with serial %s; connected: %s" % (args["serial"], sorted(ids)))
            kw["device_id"] = ids[args["serial"]]
        dev = PyK4A(cfg, **kw); dev.start(); calib_json = dev.calibration_raw; serial = dev.serial
        read = dev.get_capture
except Exception as exc:
    send({"type": "error", "what": "open", "message": repr(exc)})
    sys.exit(3)
send({"type": "hello", "calibration_json": calib_json, "serial": serial, "pyk4a": getattr(pyk4a, "__version__", "?")})
def commands():
    for line in sys.stdin:
        cmd = json.loads(line)
        try:
            if args.get("playback"):
                raise RuntimeError("a recording cannot change its exposure")
            locked = cmd["locked"]
            dev.exposure_mode_auto = not locked
            dev.whitebalance_mode_auto = not locked
            if locked:
                dev.exposure = int(cmd["exposure_us"])
                dev.gain = int(cmd["gain"])
                dev.whitebalance = int(cmd["white_balance_K"])
            send({"type": "exposure", "exposure_us": dev.exposure, "gain": dev.gain,
                  "white_balance_K": dev.whitebalance, "auto": bool(dev.exposure_mode_auto)})
        except Exception as exc:
            send({"type": "exposure", "error": repr(exc)})
    sys.exit(0)
threading.Thread(target=commands, daemon=True).start()
while True:
    try:
        cap = read()
    except EOFError:
        send({"type": "end"}); break
    except Exception as exc:
        send({"type": "error", "what": "capture", "message": repr(exc)}); break
    color = bytes(cap.color) if cap.color is not None else b""
    depth = np.ascontiguousarray(cap.depth, dtype="<u2") if cap.depth is not None else None
    dbytes = depth.tobytes() if depth is not None else b""
    try:
        exposure_us = cap.color_exposure_usec  # a recording has none
    except Exception:
        exposure_us = None
    send({"type": "capture", "color_ts_us": cap.color_timestamp_usec, "depth_ts_us": cap.depth_timestamp_usec,
          "exposure_us": exposure_us, "color_len": len(color), "depth_len": len(dbytes),
          "depth_shape": list(depth.shape) if depth is not None else None}, color, dbytes)
"""
"""The helper process's program (run by an interpreter with pyk4a-bundle and numpy<2). On
stdout, messages ``u32 LE header length, JSON header, payloads``: ``hello`` (the factory
calibration JSON, the serial), then one ``capture`` per capture (MJPG colour bytes, then depth
as u16 LE [mm]), ``exposure`` replies, ``end``, or ``error`` (``what``: import, open, capture).
On stdin, one JSON line per exposure command."""


def _read_exact(stream: IO[bytes], n: int) -> bytes:
    data = stream.read(n) if n else b""
    if len(data) != n:
        raise DeviceDisconnectedError("the Kinect helper process ended")
    return data


def read_helper_message(stream: IO[bytes]) -> tuple[dict[str, Any], list[bytes]]:
    """One message of :data:`HELPER_SOURCE` from ``stream``: header and its payloads."""
    (n,) = struct.unpack("<I", _read_exact(stream, 4))
    header = json.loads(_read_exact(stream, n))
    payloads: list[bytes] = []
    if header.get("type") == "capture":
        payloads = [_read_exact(stream, header["color_len"]), _read_exact(stream, header["depth_len"])]
    return header, payloads


class AzureKinectCamera(_K4aCamera):
    """An Azure Kinect (or an Orbbec Femto through the K4A wrapper) through pyk4a in a helper
    process (see the module docstring).

    Args:
        helper_python: The interpreter that imports pyk4a (a venv with ``pyk4a-bundle`` and
            ``numpy<2``); its absence or a failing import is a DeviceError saying so.
        serial: Device serial number ("" = the only one connected).
        color_resolution: K4A colour mode (``720p``, ...); colour is MJPG.
        depth_mode: K4A depth mode (``NFOV_UNBINNED``, ...).
        rate_Hz: 5, 15 or 30.
        playback: Replay this recording with pyk4a's playback instead of a device (checks the
            helper path against libk4a; also a dry run).
        exposure: Applied on connect when ``locked``.
        open_timeout_s: How long the helper may take to open the device [s].
    """

    def __init__(
        self,
        helper_python: str,
        *,
        serial: str = "",
        color_resolution: str = "720p",
        depth_mode: str = "NFOV_UNBINNED",
        rate_Hz: float = 5.0,
        playback: str = "",
        exposure: ExposureSettings | None = None,
        clock: Clock | None = None,
        name: str = "fixed_camera",
        open_timeout_s: float = 20.0,
    ) -> None:
        if rate_Hz not in (5.0, 15.0, 30.0):
            raise InvalidCommandError(f"{name}: an Azure Kinect runs at 5, 15 or 30 Hz, not {rate_Hz}")
        if color_resolution not in COLOR_MODES or depth_mode not in DEPTH_MODES:
            raise InvalidCommandError(f"{name}: unknown mode {color_resolution!r} / {depth_mode!r}")
        settings = exposure or ExposureSettings(exposure_s=0.0125, gain=128.0, white_balance_K=4500.0, locked=False)
        super().__init__(name, rate_Hz, settings, clock)
        self.helper_python = helper_python
        self.args = {"serial": serial, "color": color_resolution, "depth": depth_mode, "fps": int(rate_Hz),
                     "playback": playback}  # fmt: skip
        self.color_resolution, self.depth_mode = color_resolution, depth_mode
        self._requested = settings
        self.open_timeout_s = open_timeout_s
        self._proc: subprocess.Popen[bytes] | None = None
        self._replies: list[dict[str, Any]] = []
        self._reply = threading.Condition()
        self.serial = serial
        self._ended = False

    def _open(self) -> None:
        if self._ended:
            raise DeviceDisconnectedError(f"{self.name}: end of the played-back recording {self.args['playback']}")
        if not Path(self.helper_python).exists():
            raise DeviceError(
                f"{self.name}: no helper interpreter at {self.helper_python!r}; create one with "
                "`python3.11 -m venv .venv-k4a && .venv-k4a/bin/pip install pyk4a-bundle 'numpy<2'` and set "
                "[bench.fixed_camera] helper_python"
            )
        proc = subprocess.Popen(
            [self.helper_python, "-c", HELPER_SOURCE, json.dumps(self.args)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        )  # fmt: skip
        assert proc.stdout is not None
        timer = threading.Timer(self.open_timeout_s, proc.kill)
        timer.start()
        try:
            header, _ = read_helper_message(proc.stdout)
        except DeviceDisconnectedError:
            err = proc.stderr.read().decode(errors="replace")[-2000:] if proc.stderr else ""
            proc.kill()
            raise DeviceError(
                f"{self.name}: the Kinect helper {self.helper_python} ended while opening: {err}"
            ) from None
        finally:
            timer.cancel()
        if header["type"] == "error":
            proc.kill()
            hint = ""
            if header["what"] == "import":
                hint = f"; {self.helper_python} must have `pip install pyk4a-bundle 'numpy<2'`"
            raise DeviceError(f"{self.name}: the Kinect helper failed to {header['what']}: {header['message']}{hint}")
        self.serial = header.get("serial", self.serial)
        calib = K4aCalibration.from_json(header["calibration_json"], self.color_resolution, self.depth_mode)
        if self._calib is None:
            self._set_calibration(calib)
        self._proc = proc
        if self._requested.locked and not self.args["playback"]:
            self._exposure = self._apply_exposure(self._requested)

    def _release(self) -> None:
        proc, self._proc = self._proc, None
        if proc is None:
            return
        with contextlib.suppress(OSError):
            if proc.stdin is not None:
                proc.stdin.close()
        proc.terminate()
        try:
            proc.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()

    def _grab(self) -> Grab | None:
        proc = self._proc
        if proc is None or proc.stdout is None:
            raise DeviceDisconnectedError(f"{self.name}: the Kinect helper is not running")
        while True:
            header, payloads = read_helper_message(proc.stdout)
            kind = header["type"]
            if kind == "exposure":
                with self._reply:
                    self._replies.append(header)
                    self._reply.notify_all()
                continue
            if kind == "end":
                self._ended = True
                raise DeviceDisconnectedError(f"{self.name}: end of the played-back recording")
            if kind == "error":
                raise DeviceDisconnectedError(f"{self.name}: the Kinect helper failed: {header['message']}")
            color, depth_bytes = payloads
            depth = None
            if header.get("depth_shape"):
                h, w = header["depth_shape"]
                depth = np.frombuffer(depth_bytes, "<u2").reshape(h, w)
            ts_us = header["color_ts_us"] if color else header["depth_ts_us"]
            exposure_us = header.get("exposure_us")
            return self._frame(ts_us * 1e-6, color or None, depth, None if exposure_us is None else exposure_us * 1e-6)

    def _apply_exposure(self, settings: ExposureSettings) -> ExposureSettings:
        proc = self._proc
        if proc is None or proc.stdin is None:
            self._requested = settings
            return settings
        cmd = {"locked": settings.locked, "exposure_us": settings.exposure_s * 1e6, "gain": settings.gain,
               "white_balance_K": settings.white_balance_K}  # fmt: skip
        with self._reply:
            self._replies.clear()
        proc.stdin.write((json.dumps(cmd) + "\n").encode())
        proc.stdin.flush()
        deadline = time.monotonic() + 2.0
        with self._reply:
            if not self._reply.wait_for(lambda: bool(self._replies), max(0.0, deadline - time.monotonic())):
                raise StaleDataError(self.name, 2.0, 2.0)
            reply = self._replies.pop(0)
        if "error" in reply:
            raise DeviceError(f"{self.name}: the Kinect refused the exposure settings: {reply['error']}")
        self._requested = settings
        return ExposureSettings(
            exposure_s=reply["exposure_us"] * 1e-6, gain=float(reply["gain"]),
            white_balance_K=float(reply["white_balance_K"]), locked=not reply["auto"],
        )  # fmt: skip


def helper_problem(helper_python: str) -> str | None:
    """Why ``helper_python`` cannot run the Kinect helper (None: it imports pyk4a)."""
    if not helper_python:
        return "no [bench.fixed_camera] helper_python (an interpreter with pyk4a-bundle and numpy<2)"
    if not Path(helper_python).exists():
        return f"helper_python {helper_python!r} does not exist"
    try:
        res = subprocess.run([helper_python, "-c", "import pyk4a"], capture_output=True, timeout=30, check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"helper_python {helper_python!r} does not run: {exc}"
    if res.returncode != 0:
        last = res.stderr.decode(errors="replace").strip().splitlines()[-1:] or ["?"]
        return f"{helper_python} cannot import pyk4a ({last[0]}); pip install pyk4a-bundle 'numpy<2' there"
    return None


__all__ = [
    "COLOR_MODES",
    "DEPTH_MODES",
    "HELPER_SOURCE",
    "STALE_AFTER_PERIODS",
    "AzureKinectCamera",
    "DepthRegistration",
    "K4aCalibration",
    "K4aCameraModel",
    "K4aCapture",
    "K4aPlaybackCamera",
    "K4aRecording",
    "K4aTrack",
    "fit_dist5",
    "helper_problem",
    "read_helper_message",
]
