"""The lifecycle every device shares, real or mock.

``connect()`` opens the device, ``close()`` releases it (idempotent, safe in ``finally``), a
``with`` block does both, ``is_connected`` tells, and ``health()`` summarises. Methods that
need a connection are wrapped with :func:`requires_connection`, which raises
:class:`~pbhw.errors.NotConnectedError` naming the device.
"""

from __future__ import annotations

import functools
from abc import ABC, abstractmethod
from collections.abc import Callable
from types import TracebackType
from typing import Concatenate, ParamSpec, Self, TypeVar

from pbhw.errors import NotConnectedError
from pbhw.samples import Health

P = ParamSpec("P")
R = TypeVar("R")
D = TypeVar("D", bound="Device")


def requires_connection(method: Callable[Concatenate[D, P], R]) -> Callable[Concatenate[D, P], R]:
    """Make ``method`` raise :class:`NotConnectedError` while the device is not connected."""

    @functools.wraps(method)
    def guarded(self: D, *args: P.args, **kwargs: P.kwargs) -> R:
        if not self.is_connected:
            raise NotConnectedError(f"{self.name} is not connected; call connect() or use 'with'")
        return method(self, *args, **kwargs)

    return guarded


class Device(ABC):
    """Base of every device interface."""

    def __init__(self, name: str) -> None:
        self.name = name

    @property
    @abstractmethod
    def is_connected(self) -> bool:
        """Whether the device is open and usable."""

    @abstractmethod
    def connect(self) -> None:
        """Open the device. Raises a :class:`~pbhw.errors.DeviceError` on failure."""

    @abstractmethod
    def close(self) -> None:
        """Release the device. Idempotent; never raises for an already closed device."""

    @abstractmethod
    def health(self) -> Health:
        """Connection state, whether it works normally, and its error counters."""

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
