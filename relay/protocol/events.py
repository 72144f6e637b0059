"""Events the decoders hand back (calc-stream.md sections 2 and 5)."""

from __future__ import annotations

from dataclasses import dataclass

from relay.model import Frame


@dataclass(frozen=True, slots=True)
class FrameReceived:
    """A valid frame and the exact bytes it was decoded from."""

    frame: Frame
    raw: bytes


@dataclass(frozen=True, slots=True)
class BytesDiscarded:
    """A run of bytes that held no valid frame: one event per bad run."""

    count: int
    reason: str


@dataclass(frozen=True, slots=True)
class HeaderReceived:
    """A string stream's channel-header line (``01-X-x 01-X-y ...``)."""

    columns: tuple[str, ...]


Event = FrameReceived | BytesDiscarded | HeaderReceived
