"""Fixtures built from the spec's layout with numpy and struct, never by the decoder.

``make_payload`` draws random unit quaternions and random values; ``build_binary`` lays
out a binary frame byte by byte as calc-stream.md section 2 describes it; ``feed_all``
feeds a stream whole, one byte at a time and in random splits and checks that the three
agree.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from relay.protocol.events import BytesDiscarded, Event, FrameReceived

CALC_PAIR = (0x88FF, 0x99FF)
GUIDE_PAIR = (0xDDFF, 0xEEFF)


@dataclass
class Spec:
    """What a fixture frame was built from."""

    data: NDArray[np.float32]  # (n, 16)
    contacts: NDArray[np.float32]  # (2,)
    avatar: int = 0
    name: bytes = b"Avatar00"
    name_field: bytes = field(default=b"")
    frame_index: int = 0
    version: tuple[int, int, int, int] = (1, 0, 0, 0)  # major, minor, revision, build
    pair: tuple[int, int] = CALC_PAIR
    placement: str = "after-body"
    reserved: bytes = bytes(12)


def make_payload(rng: np.random.Generator, n: int) -> NDArray[np.float32]:
    """(n, 16) float32: random values, unit quaternions in columns 6-9."""
    data = rng.normal(0.0, 2.0, size=(n, 16)).astype(np.float32)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    data[:, 6:10] = q.astype(np.float32)
    return data


def make_spec(
    rng: np.random.Generator,
    n: int = 59,
    *,
    pair: tuple[int, int] = CALC_PAIR,
    placement: str = "after-body",
    frame_index: int | None = None,
    avatar: int = 0,
    name: bytes = b"Avatar00",
) -> Spec:
    contacts = rng.integers(0, 2, size=2).astype(np.float32)
    nf = name + bytes(32 - len(name))
    if rng.random() < 0.5:  # bytes after the NUL must survive too
        junk = bytes(rng.integers(1, 256, size=32 - len(name) - 1, dtype=np.uint8))
        nf = name + b"\0" + junk
    return Spec(
        data=make_payload(rng, n),
        contacts=contacts,
        avatar=avatar,
        name=name,
        name_field=nf,
        frame_index=int(rng.integers(0, 2**32)) if frame_index is None else frame_index,
        version=tuple(int(v) for v in rng.integers(0, 256, size=4)),  # type: ignore[arg-type]
        pair=pair,
        placement=placement,
        reserved=bytes(rng.integers(0, 256, size=12, dtype=np.uint8)),
    )


def payload_floats(spec: Spec) -> NDArray[np.float32]:
    n = spec.data.shape[0]
    flat = spec.data.reshape(-1)
    if n > 21 and spec.placement == "after-body":
        return np.concatenate([flat[: 21 * 16], spec.contacts, flat[21 * 16 :]])
    return np.concatenate([flat, spec.contacts])


def build_binary(spec: Spec, *, data_count: int | None = None) -> bytes:
    """The frame's bytes, laid out field by field (calc-stream.md section 2)."""
    floats = payload_floats(spec).astype("<f4")
    count = len(floats) if data_count is None else data_count
    major, minor, revision, build = spec.version
    header = (
        struct.pack("<H", spec.pair[0])
        + bytes([build, revision, minor, major])
        + struct.pack("<II", count, spec.avatar)
        + (spec.name_field or spec.name.ljust(32, b"\0"))
        + struct.pack("<I", spec.frame_index)
        + spec.reserved
        + struct.pack("<H", spec.pair[1])
    )
    assert len(header) == 64
    return header + floats.tobytes()


def build_bvh(rng: np.random.Generator, count: int = 180, *, flags: bytes = b"\x01\x00") -> bytes:
    """A BVH-stream frame, newer header (section 8): u16 count + 2 flag bytes."""
    header = (
        struct.pack("<H", 0xDDFF)
        + bytes([0, 0, 1, 1])
        + struct.pack("<H", count)
        + flags
        + struct.pack("<I", 0)
        + b"Avatar00".ljust(32, b"\0")
        + struct.pack("<I", 7)
        + bytes(12)
        + struct.pack("<H", 0xEEFF)
    )
    return header + rng.normal(0, 30, size=count).astype("<f4").tobytes()


def garbage(rng: np.random.Generator, size: int) -> bytes:
    """Random bytes with no start token in them (so the expected runs are exact)."""
    b = bytearray(rng.integers(0, 256, size=size, dtype=np.uint8).tobytes())
    for i in range(len(b)):
        if b[i] == 0xFF:
            b[i] = 0x7F
    return bytes(b)


def splits(data: bytes, rng: np.random.Generator) -> list[bytes]:
    out = []
    i = 0
    while i < len(data):
        step = int(rng.integers(1, 5000))
        out.append(data[i : i + step])
        i += step
    return out


def _feed(factory: Callable[[], Any], chunks: Sequence[bytes]) -> tuple[list[Event], Any]:
    dec = factory()
    events: list[Event] = []
    for c in chunks:
        dec.receive_data(c)
        events.extend(dec.events_received())
    dec.receive_eof()
    events.extend(dec.events_received())
    return events, dec


def feed_all(
    factory: Callable[[], Any],
    data: bytes,
    seed: int = 0,
    *,
    bytewise: bool = True,
    key: Callable[[Sequence[Event]], object] | None = None,
) -> tuple[list[Event], Any]:
    """Feed whole, byte by byte and in random splits; assert the same events come out
    (compared through ``key``, by default ``describe``)."""
    key = key or describe
    whole, dec = _feed(factory, [data])
    ways = [splits(data, np.random.default_rng(seed))]
    if bytewise:
        ways.append([data[i : i + 1] for i in range(len(data))])
    for chunks in ways:
        got, _ = _feed(factory, chunks)
        assert key(got) == key(whole)
    return whole, dec


def describe(events: Sequence[Event]) -> list[tuple[object, ...]]:
    """A comparable form of an event list."""
    out: list[tuple[object, ...]] = []
    for ev in events:
        if isinstance(ev, FrameReceived):
            out.append(("frame", ev.raw, ev.frame.contact_placement))
        elif isinstance(ev, BytesDiscarded):
            out.append(("discard", ev.count, ev.reason))
        else:
            out.append(("header", ev.columns))
    return out


def frames(events: Sequence[Event]) -> list[FrameReceived]:
    return [e for e in events if isinstance(e, FrameReceived)]


def discards(events: Sequence[Event]) -> list[BytesDiscarded]:
    return [e for e in events if isinstance(e, BytesDiscarded)]
