"""Binary Calc frames (calc-stream.md sections 2-3): decoder and exact encoder."""

from __future__ import annotations

import struct

import numpy as np

from relay.model import Frame

HEADER = struct.Struct("<H4BII32sI12sH")
"""start token, version (build, revision, minor, major), DataCount, avatar index,
name, frame index, reserved, end token: 64 bytes, little-endian, packed."""
assert HEADER.size == 64


def encode_frame(frame: Frame) -> bytes:
    """The binary frame for ``frame``: the exact inverse of the decoder."""
    data = np.ascontiguousarray(frame.data, dtype="<f4")
    n = data.shape[0]
    contacts = np.asarray(frame.contacts, dtype="<f4").tobytes()
    body = data.tobytes()
    if n > 21 and frame.contact_placement == "after-body":
        cut = 21 * 16 * 4
        payload = body[:cut] + contacts + body[cut:]
    else:
        payload = body + contacts
    name = frame.name_field
    if name is None:
        name = frame.name.encode("utf-8")[:32]
    major, minor, revision, build = frame.version
    header = HEADER.pack(
        frame.tokens.start,
        build,
        revision,
        minor,
        major,
        n * 16 + 2,
        frame.avatar,
        name,
        frame.frame_index,
        frame.reserved,
        frame.tokens.end,
    )
    return header + payload
