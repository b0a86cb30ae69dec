"""A K4A recording (``.mkv`` as ``k4arecorder`` writes it), read with no SDK.

:class:`K4aRecording` reads the Matroska container itself: the tracks, the tags, the attached
factory calibration, and the captures in order (:class:`K4aCapture`: MJPG colour, raw 16-bit
big-endian depth [mm], FOURCC ``b16g``). :class:`~pbhw.drivers.azure_kinect.K4aPlaybackCamera`
replays it. In full: docs/drivers.md.
"""

from __future__ import annotations

import io
import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np
from numpy.typing import NDArray

from pbhw.errors import CalibrationError, DeviceError

K4A_MODE_NAMES = {"MJPG_720P": "720p", "MJPG_1080P": "1080p", "MJPG_1440P": "1440p", "MJPG_2160P": "2160p",
                  "MJPG_1536P": "1536p", "MJPG_3072P": "3072p"}  # fmt: skip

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
