"""Frames for the hub and publisher tests: random payloads, exact binary bytes."""

from __future__ import annotations

import msgpack
import numpy as np
import orjson

from relay.model import Frame
from relay.protocol.binary import encode_frame


def make_frame(
    index: int, *, avatar: int = 0, bones: int = 59, rng: np.random.Generator | None = None
) -> tuple[Frame, bytes]:
    """A frame with random positions and unit quaternions, and its binary bytes."""
    rng = rng or np.random.default_rng(index + 1000 * avatar)
    data = rng.normal(size=(bones, 16)).astype(np.float32)
    q = data[:, 6:10]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    frame = Frame(
        avatar=avatar,
        name=f"Avatar{avatar:02d}",
        frame_index=index,
        data=data,
        contacts=(float(index % 2), 1.0 - float(index % 2)),
    )
    return frame, encode_frame(frame)


class MemorySink:
    """A subscriber sink that keeps what it was given; ``writable`` plays the transport
    buffer's bound."""

    def __init__(self, framing: object | None = None) -> None:
        self.chunks: list[bytes] = []
        self.writable = True
        self.closed: tuple[int, str] | None = None
        if framing is not None:
            self.framing = framing

    def write(self, data: bytes) -> None:
        self.chunks.append(data)

    def can_write(self) -> bool:
        return self.writable and self.closed is None

    def close(self, code: int, reason: str) -> None:
        self.closed = (code, reason)


class Clock:
    """A clock the test sets (``now``, seconds), for ``Hub(clock=...)``."""

    def __init__(self, now: float = 1000.0) -> None:
        self.now = now

    def __call__(self) -> float:
        return self.now


def frame_messages(sink: MemorySink) -> list[dict[str, object]]:
    """The frame messages a sink was given (JSON or msgpack), in order."""
    out = []
    for chunk in sink.chunks:
        msg = msgpack.unpackb(chunk) if chunk[:1] != b"{" else orjson.loads(chunk)
        if msg["type"] == "frame":
            out.append(msg)
    return out
