"""Per-trial logs in HDF5, written durably.

One file per trial. While the trial runs the samples are buffered per stream; ``close()``
writes them to ``<name>.h5.partial``, flushes and fsyncs it, and renames it to ``<name>.h5``
(a rename is atomic on POSIX), so a file with the final name is always complete: a crash
loses at most the trial in progress, whose ``.partial`` file a resumed run deletes.

Layout (any HDF5 tool opens it; ``h5dump -H trial_000.h5``)::

    /                       attrs: format, format_version, task, method, ablation, trial,
                            seed, success, cause, duration_s, config_json, ...
    /<stream>/<field>       one dataset per field, first axis = sample index
                            (e.g. /robot/time_s, /robot/q_rad, /command/tau_sent_Nm)
    /events                 attrs-free table: time_s, kind, detail (UTF-8 strings)
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import h5py
import numpy as np

from pbhw.errors import PbhwError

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
            raise ValueError(f"trial log path must end in .h5, got {self.path}")
        self.partial = self.path.with_name(self.path.stem + PARTIAL_SUFFIX)
        self.attrs = dict(attrs)
        self._streams: dict[str, dict[str, list[Any]]] = {}
        self._events: list[tuple[float, str, str]] = []
        self.closed = False

    def append(self, stream: str, **fields: Any) -> None:
        """Add one sample to ``stream``; every sample of a stream has the same fields."""
        columns = self._streams.setdefault(stream, {name: [] for name in fields})
        if columns.keys() != fields.keys():
            raise ValueError(f"stream {stream!r} has fields {sorted(columns)}, got {sorted(fields)}")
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
                    group.create_dataset(name, data=np.asarray(values), compression="gzip", compression_opts=1)
            events = f.create_group("events")
            str_dt = h5py.string_dtype("utf-8")
            events.create_dataset("time_s", data=np.array([e[0] for e in self._events], dtype=float))
            events.create_dataset("kind", data=np.array([e[1] for e in self._events], dtype=object), dtype=str_dt)
            events.create_dataset("detail", data=np.array([e[2] for e in self._events], dtype=object), dtype=str_dt)
            f.flush()
        fd = os.open(self.partial, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(self.partial, self.path)
        dir_fd = os.open(self.path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)  # make the rename itself durable
        finally:
            os.close(dir_fd)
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


def read_trial(path: str | Path) -> dict[str, Any]:
    """A trial log as ``{"attrs": {...}, "<stream>": {"<field>": array}, "events": [...]}``."""
    path = Path(path)
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise TrialLogError(f"{path}: not a readable HDF5 file ({exc})") from exc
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
    return out


def _attr(value: Any) -> Any:
    if isinstance(value, str) and value[:1] in "{[":
        try:
            return json.loads(value)
        except json.JSONDecodeError:
            return value
    if isinstance(value, np.generic):
        return value.item()
    return value
