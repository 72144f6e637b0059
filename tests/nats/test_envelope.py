"""relay.protocol.relayed: the envelope of a relayed frame and the status message."""

from __future__ import annotations

import contextlib
import json
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from relay.model import Frame, Tokens
from relay.protocol import relayed
from relay.protocol.binary import BinaryDecoder, encode_frame
from relay.protocol.events import FrameReceived
from relay.protocol.text import TextDecoder, encode_text


def make_frame(avatar: int = 0, n: int = 59, index: int = 7, placement: str = "end") -> Frame:
    rng = np.random.default_rng(avatar * 100 + index)
    data = rng.normal(size=(n, 16)).astype(np.float32)
    q = rng.normal(size=(n, 4))
    data[:, 6:10] = (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)
    return Frame(
        avatar=avatar,
        name=f"Avatar{avatar:02d}",
        frame_index=index,
        data=data,
        contacts=(1.0, 0.0),
        tokens=Tokens.CALC,
        contact_placement=placement,  # type: ignore[arg-type]
    )


@pytest.mark.parametrize("placement", ["after-body", "end"])
@pytest.mark.parametrize("n", [21, 59])
def test_binary_frame_round_trip_is_exact(placement: str, n: int) -> None:
    frame = make_frame(avatar=3, n=n, placement=placement)
    raw = encode_frame(frame)
    data = relayed.encode_entry(frame, raw, 1765640000.123456, 2**40 + 5, "binary")
    assert len(data) == relayed.HEADER.size + len(raw)  # a binary frame is its own carrier
    env, got = relayed.FrameReader().read(data)
    assert (env.t, env.seq, env.avatar, env.wire) == (1765640000.123456, 2**40 + 5, 3, "binary")
    assert env.raw == raw and env.carrier is None
    assert np.array_equal(got.data, frame.data)
    assert (got.frame_index, got.name, got.contacts) == (7, "Avatar03", (1.0, 0.0))
    assert encode_frame(got) == raw


def test_text_frame_travels_with_its_values_and_its_own_bytes() -> None:
    # a text stream with a channel header would decode differently on its own: the
    # carrier holds the values as the ingest relay decoded them
    frame = make_frame(avatar=1, n=21, index=41)
    raw = encode_text(frame)
    dec = TextDecoder()
    dec.receive_data(raw)
    (ev,) = dec.events_received()
    assert isinstance(ev, FrameReceived)
    decoded = ev.frame
    data = relayed.encode_entry(decoded, ev.raw, 5.0, 9, "text")
    env, got = relayed.FrameReader().read(data)
    assert env.wire == "text" and env.raw == ev.raw and env.carrier is not None
    assert np.array_equal(got.data, decoded.data)
    assert got.frame_index == decoded.frame_index and got.avatar == 1


def test_header_layout_is_the_documented_one() -> None:
    frame = make_frame(avatar=2)
    raw = encode_frame(frame)
    data = relayed.encode_entry(frame, raw, 12.5, 77, "binary")
    assert struct.unpack_from("<4sBBBBdQiI", data) == (b"RLYF", 1, 0, 1, 0, 12.5, 77, 2, 0)
    assert data[32:] == raw


def test_subjects() -> None:
    assert relayed.frame_subject("relay", "studio", 0) == "relay.studio.0.calc"
    assert relayed.status_subject("site.relay", "a-1") == "site.relay.a-1.status"
    assert relayed.root_subject("relay", "studio") == "relay.studio.>"
    for bad in ("", "a.b", "a b", "*", ">", "é"):
        with pytest.raises(ValueError, match="subject token"):
            relayed.check_token(bad, "name")
    with pytest.raises(ValueError, match="prefix"):
        relayed.check_prefix("relay..x")


def _good() -> bytes:
    frame = make_frame()
    return relayed.encode_entry(frame, encode_frame(frame), 1.0, 1, "binary")


BAD: list[tuple[bytes, str]] = [
    (b"", "shorter than"),
    (b"RLYF", "shorter than"),
    (b"XXXX" + _good()[4:], "magic"),
    (_good()[:4] + b"\x02" + _good()[5:], "version"),
    (_good()[:5] + b"\x02" + _good()[6:], "wire"),
    (_good()[:6] + b"\x05" + _good()[7:], "placement"),
    (_good()[:7] + b"\x02" + _good()[8:], "flags"),
    (_good()[:8] + struct.pack("<d", float("nan")) + _good()[16:], "Unix time"),
    (_good()[:24] + struct.pack("<i", -1) + _good()[28:], "avatar"),
    (_good()[:28] + struct.pack("<I", 5) + _good()[32:], "carrier length"),
    (_good()[:7] + b"\x01" + _good()[8:28] + struct.pack("<I", 10**6) + _good()[32:], "carrier"),
    (_good()[:32], "no frame bytes"),
    (_good()[:-1], "do not decode"),
    (_good() + b"\xff\x88", "do not decode"),
    (_good() + _good()[32:], "do not decode"),
    (_good()[:32] + b"x" * 3000, "do not decode"),
    (_good()[:24] + struct.pack("<i", 4) + _good()[28:], "avatar 0 in an envelope of 4"),
    (relayed.encode(b"1 2 3||", t=1, seq=1, avatar=0, wire="text", placement="end"), "text"),
]


@pytest.mark.parametrize(("data", "why"), BAD, ids=[w for _, w in BAD])
def test_bad_envelopes_are_refused_by_name(data: bytes, why: str) -> None:
    reader = relayed.FrameReader()
    with pytest.raises(relayed.EnvelopeError, match=why):
        reader.read(data)
    # and the reader is not left in a bad state
    env, frame = reader.read(_good())
    assert env.seq == 1 and frame.n_bones == 59


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=5000))
def test_arbitrary_bytes_never_raise_anything_but_envelope_error(data: bytes) -> None:
    reader = relayed.FrameReader()
    with contextlib.suppress(relayed.EnvelopeError):
        reader.read(data)
    assert reader.read(_good())[0].seq == 1


@settings(max_examples=200, deadline=None)
@given(st.binary(min_size=1, max_size=200), st.integers(0, 60))
def test_mutated_headers_are_refused_or_exact(noise: bytes, at: int) -> None:
    good = bytearray(_good())
    good[at : at + len(noise)] = noise[: max(0, len(good) - at)]
    try:
        env, frame = relayed.FrameReader().read(bytes(good))
    except relayed.EnvelopeError:
        return
    # accepted: then it is a whole frame whose bytes are exactly what travelled
    dec = BinaryDecoder(contacts=env.placement)
    dec.receive_data(env.raw)
    (ev,) = dec.events_received()
    assert isinstance(ev, FrameReceived) and np.array_equal(ev.frame.data, frame.data)


def test_status_round_trip_and_refusals() -> None:
    data = relayed.encode_status(
        relay="studio",
        session="abc",
        source="stale",
        detail="no frames for 0.6 s",
        kind="tcp",
        rate_hz=120.0,
        t=5.0,
        skeleton="axis-neuron",
        export={"orientation": "sensor-global"},
    )
    status = relayed.decode_status(data)
    assert status["source"] == "stale" and status["relay"] == "studio"
    assert status["export"] == {"orientation": "sensor-global"}
    for bad, why in [
        (b"", "not JSON"),
        (b"\xff\xfe", "not JSON"),
        (b"[1, 2]", "type"),
        (b'{"type": "frame"}', "type"),
        (b'{"type": "status", "source": "on fire"}', "not a state"),
        (json.dumps({"type": "status", "source": "live", "detail": 3}).encode(), "detail"),
        (b" " * (relayed.MAX_STATUS_BYTES + 1), "too long"),
    ]:
        with pytest.raises(relayed.EnvelopeError, match=why):
            relayed.decode_status(bad)
