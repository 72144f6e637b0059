"""A decoder that tells the binary from the string Calc stream by its first bytes.

A binary frame starts with ``FF 88`` or ``FF DD`` (calc-stream.md section 2); the string
form (section 5) is printable ASCII. The decision is taken on the first bytes:

- a byte that is neither printable ASCII nor whitespace (``0xFF`` of a start token, or
  the float bytes of a frame joined mid-stream) means binary;
- 64 printable bytes, or a printable line ended by ``\\n`` or ``||``, mean text.

Until then (at most 64 bytes) the bytes are held; at EOF an undecided stream is text if it
is all printable. Afterwards every call goes to the chosen decoder.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

from relay.model import ContactPlacement
from relay.protocol.binary import BinaryDecoder
from relay.protocol.events import Event
from relay.protocol.text import TextDecoder

Wire = Literal["binary", "text"]
DECIDE_AFTER = 64
_PRINTABLE = frozenset(range(0x20, 0x7F)) | {0x09, 0x0A, 0x0D}


def sniff(prefix: bytes, eof: bool = False) -> Wire | None:
    """``binary``, ``text``, or None when ``prefix`` does not tell yet."""
    if any(b not in _PRINTABLE for b in prefix):
        return "binary"
    if len(prefix) >= DECIDE_AFTER or b"\n" in prefix or b"||" in prefix:
        return "text"
    if eof and prefix:
        return "text"
    return None


class AutoDecoder:
    """Same interface as ``BinaryDecoder`` and ``TextDecoder``; ``kind`` tells which.

    Keyword options are passed to whichever decoder is chosen (both accept the same ones).
    """

    def __init__(self, **options: object) -> None:
        self._options = options
        # Fail on bad options now, not when the first bytes arrive.
        BinaryDecoder(**options)  # type: ignore[arg-type]
        TextDecoder(**options)  # type: ignore[arg-type]
        self._prefix = b""
        self._decoder: BinaryDecoder | TextDecoder | None = None
        self._kind: Wire | None = None
        self._eof = False

    @property
    def kind(self) -> Wire | None:
        """``binary`` or ``text`` once decided, else None."""
        return self._kind

    @property
    def decoder(self) -> BinaryDecoder | TextDecoder | None:
        return self._decoder

    @property
    def contact_placement(self) -> ContactPlacement | None:
        return self._decoder.contact_placement if self._decoder else None

    def _choose(self, kind: Wire) -> BinaryDecoder | TextDecoder:
        factory: Callable[..., BinaryDecoder | TextDecoder] = (
            BinaryDecoder if kind == "binary" else TextDecoder
        )
        self._kind = kind
        self._decoder = factory(**self._options)
        prefix, self._prefix = self._prefix, b""
        if prefix:
            self._decoder.receive_data(prefix)
        return self._decoder

    def receive_data(self, data: bytes | bytearray | memoryview) -> None:
        if self._eof:
            raise RuntimeError("receive_data() after receive_eof()")
        if self._decoder is not None:
            self._decoder.receive_data(data)
            return
        room = DECIDE_AFTER - len(self._prefix)
        head = bytes(memoryview(data)[:room])
        self._prefix += head
        kind = sniff(self._prefix)
        if kind is None:
            return
        decoder = self._choose(kind)
        rest = memoryview(data)[len(head) :]
        if len(rest):
            decoder.receive_data(rest)

    def receive_eof(self) -> None:
        if self._eof:
            return
        self._eof = True
        decoder = self._decoder
        if decoder is None:
            kind = sniff(self._prefix, eof=True)
            if kind is None:
                return  # nothing ever arrived
            decoder = self._choose(kind)
        decoder.receive_eof()

    def events_received(self) -> list[Event]:
        return self._decoder.events_received() if self._decoder is not None else []

    def stats(self) -> dict[str, object]:
        base: dict[str, object] = (
            self._decoder.stats()
            if self._decoder is not None
            else {"frames": 0, "bytes_in": len(self._prefix), "buffered_bytes": len(self._prefix)}
        )
        return {**base, "wire": self._kind}
