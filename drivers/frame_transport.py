"""The link a :class:`~pbhw.drivers.sensor_board_link.LinkedSensorBoard` talks over: protocol
frames (``firmware/PROTOCOL.md``) sent and received, as serial bytes
(:mod:`pbhw.drivers.sensor_board_serial`) or CAN messages (:mod:`pbhw.drivers.sensor_board_can`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod

from pbhw.drivers import board_protocol as bp


class FrameTransport(ABC):
    """Sends and receives protocol frames; raises DeviceDisconnectedError when the link fails."""

    description: str = "transport"

    @abstractmethod
    def open(self) -> None:
        """Open the link (DeviceDisconnectedError if it cannot be opened now)."""

    @abstractmethod
    def close(self) -> None:
        """Close the link; idempotent."""

    @property
    @abstractmethod
    def is_open(self) -> bool: ...

    @abstractmethod
    def send(self, msg_type: int, seq: int, payload: bytes) -> None:
        """Send one frame."""

    @abstractmethod
    def receive(self, timeout_s: float) -> list[bp.Frame]:
        """Frames received within ``timeout_s`` [s] (returns as soon as any arrived)."""

    @abstractmethod
    def foreign_version(self) -> int | None:
        """The protocol version of the last well-formed frame of another version, if any."""

    @abstractmethod
    def restart(self) -> None:
        """Forget partial input and the sender's sequence (a new session)."""

    @abstractmethod
    def counters(self) -> dict[str, int]:
        """Link-level counters (CRC and framing errors, sequence gaps, ...)."""
