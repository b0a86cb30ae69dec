"""Per-trial logs in HDF5, written durably.

One file per trial. While the trial runs the samples are buffered per stream; ``close()``
writes them to ``<name>.h5.partial``, flushes and fsyncs it, and renames it to ``<name>.h5``
(a rename is atomic on POSIX), so a file with the final name is always complete: a crash
loses at most the trial in progress, whose ``.partial`` file a resumed run deletes.

Every dataset carries HDF5's Fletcher-32 checksum, verified whenever it is read; the run's
manifest also records each finished log's SHA-256 (:func:`file_digest`), which covers the
attributes and the event strings that the dataset checksums do not.

Layout (any HDF5 tool opens it; ``h5dump -H trial_000.h5``)::

    /                       attrs: format, format_version, task, method, ablation, trial,
                            seed, success, cause, duration_s, config_json, ...
    /<stream>/<field>       one dataset per field, first axis = sample index
                            (e.g. /robot/time_s, /robot/q_rad, /command/tau_sent_Nm)
    /events                 attrs-free table: time_s, kind, detail (UTF-8 strings), in time
                            order (events of equal time in the order they were recorded)
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import h5py
import numpy as np

from pbhw.durable_file import fsync_folder
from pbhw.errors import InvalidArgumentError, PbhwError

FORMAT = "pbhw-trial"
FORMAT_VERSION = 1
PARTIAL_SUFFIX = ".h5.partial"


class TrialLogError(PbhwError):
    """A trial log is malformed or incomplete."""


class TrialLogWriter:
    """Collects one trial's streams and writes them durably on ``close()``."""

    def __init__(self, path: str | Path, attrs: dict[str, Any]) -> None:
        self.path = Path(path)
        if self.path.suffix != ".h5":
            raise InvalidArgumentError(f"trial log path must end in .h5, got {self.path}")
        self.partial = self.path.with_name(self.path.stem + PARTIAL_SUFFIX)
        self.attrs = dict(attrs)
        self._streams: dict[str, dict[str, list[Any]]] = {}
        self._events: list[tuple[float, str, str]] = []
        self.closed = False

    def append(self, stream: str, **fields: Any) -> None:
        """Add one sample to ``stream``; every sample of a stream has the same fields."""
        columns = self._streams.get(stream)
        if columns is None:
            columns = self._streams[stream] = {name: [] for name in fields}
        elif columns.keys() != fields.keys():
            raise InvalidArgumentError(f"stream {stream!r} has fields {sorted(columns)}, got {sorted(fields)}")
        for name, value in fields.items():
            columns[name].append(value)

    def event(self, time_s: float, kind: str, detail: str = "") -> None:
        """Record an event (safety intervention, fault, phase change, ...)."""
        self._events.append((float(time_s), kind, detail))

    def close(self, **result_attrs: Any) -> Path:
        """Write everything, fsync, and rename to the final name. Returns the final path."""
        if self.closed:
            raise TrialLogError(f"{self.path} is already closed")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        attrs = {**self.attrs, **result_attrs, "format": FORMAT, "format_version": FORMAT_VERSION}
        with h5py.File(self.partial, "w") as f:
            for key, value in attrs.items():
                f.attrs[key] = json.dumps(value) if isinstance(value, dict | list) else value
            for stream, columns in self._streams.items():
                group = f.create_group(stream)
                for name, values in columns.items():
                    _dataset(group, name, np.asarray(values))
            events = f.create_group("events")
            str_dt = h5py.string_dtype("utf-8")
            ordered = sorted(self._events, key=lambda e: e[0])  # stable: ties keep their order
            _dataset(events, "time_s", np.array([e[0] for e in ordered], dtype=float))
            _dataset(events, "kind", np.array([e[1] for e in ordered], dtype=object), dtype=str_dt)
            _dataset(events, "detail", np.array([e[2] for e in ordered], dtype=object), dtype=str_dt)
            f.flush()
        fd = os.open(self.partial, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(self.partial, self.path)
        fsync_folder(self.path.parent)  # make the rename itself durable
        self.closed = True
        return self.path

    def discard(self) -> None:
        """Drop the trial (nothing is written; a stale partial file is removed)."""
        self.partial.unlink(missing_ok=True)
        self.closed = True

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if not self.closed:
            self.discard()


def _dataset(group: h5py.Group, name: str, data: np.ndarray, dtype: Any = None) -> None:
    """A dataset with a Fletcher-32 checksum, gzip-compressed. HDF5 filters neither an empty
    dataset (it cannot be chunked) nor variable-length strings: those are stored plain and
    covered by the manifest's digest only."""
    if data.size == 0 or (dtype is not None and h5py.check_string_dtype(dtype) is not None):
        group.create_dataset(name, data=data, dtype=dtype)
        return
    group.create_dataset(name, data=data, dtype=dtype, compression="gzip", compression_opts=1, fletcher32=True)


def file_digest(path: str | Path) -> str:
    """SHA-256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_trial(path: str | Path) -> dict[str, Any]:
    """A trial log as ``{"attrs": {...}, "<stream>": {"<field>": array}, "events": [...]}``.

    Raises:
        TrialLogError: the file is missing, truncated, fails a dataset checksum, or is not a
            trial log of this format.
    """
    path = Path(path)
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise TrialLogError(f"{path}: not a readable HDF5 file ({exc})") from exc
    try:
        with f:
            if f.attrs.get("format") != FORMAT:
                raise TrialLogError(f"{path}: not a {FORMAT} file")
            out: dict[str, Any] = {"attrs": {k: _attr(v) for k, v in f.attrs.items()}}
            for name, group in f.items():
                if name == "events":
                    kinds = [k.decode() if isinstance(k, bytes) else k for k in group["kind"][()]]
                    details = [d.decode() if isinstance(d, bytes) else d for d in group["detail"][()]]
                    out["events"] = list(zip(group["time_s"][()].tolist(), kinds, details, strict=True))
                else:
                    out[name] = {field: group[field][()] for field in group}
    except (OSError, KeyError, ValueError, TypeError, AttributeError) as exc:
        # A flipped byte in a chunk fails its checksum or its decompression (OSError); a damaged
        # structure surfaces as a missing member or a wrong kind of object.
        raise TrialLogError(f"{path}: damaged ({type(exc).__name__}: {exc})") from exc
    return out


def read_trial_attrs(path: str | Path) -> dict[str, Any]:
    """The attributes of a trial log (outcome, cause, seeds...) without reading its streams.

    Raises:
        TrialLogError: the file is missing, not HDF5, or not a trial log of this format.
    """
    path = Path(path)
    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("format") != FORMAT:
                raise TrialLogError(f"{path}: not a {FORMAT} file")
            return {k: _attr(v) for k, v in f.attrs.items()}
    except OSError as exc:
        raise TrialLogError(f"{path}: not a readable HDF5 file ({exc})") from exc


def _attr(value: Any) -> Any:
    if isinstance(value, str) and value[:1] in "{[":
        try:
            return json.loads(value)
        except json.JSONDecodeError:
            return value
    if isinstance(value, np.generic):
        return value.item()
    return value
