"""The capture format (relay/protocol/capture.py): round trips and bad input."""

from __future__ import annotations

import random
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from relay.protocol.capture import (
    MAX_HEADER_BYTES,
    MAX_RECORD_BYTES,
    CaptureError,
    CaptureHeader,
    CaptureReader,
    CaptureRecord,
    encode_break,
    encode_header,
    encode_record,
    is_capture,
    read_capture,
)

RECORDS = [(1765640000.0 + 0.008 * i, bytes([i % 256]) * (i * 37 % 500)) for i in range(1, 60)]


def capture_bytes(records: list[tuple[float, bytes]] = RECORDS, meta: dict | None = None) -> bytes:
    return encode_header(meta or {"source": "tcp://127.0.0.1:7003"}) + b"".join(
        encode_record(t, d) for t, d in records
    )


def feed(data: bytes, sizes: list[int] | None = None) -> tuple[CaptureHeader, list[CaptureRecord]]:
    reader = CaptureReader()
    events = []
    pos = 0
    for n in sizes or [len(data)]:
        reader.receive_data(data[pos : pos + n])
        events += reader.events_received()
        pos += n
    reader.receive_data(data[pos:])
    reader.receive_eof()
    events += reader.events_received()
    header, *records = events
    assert isinstance(header, CaptureHeader)
    assert all(isinstance(r, CaptureRecord) for r in records)
    return header, records  # type: ignore[return-value]


def test_layout_is_as_documented() -> None:
    data = encode_header({"a": 1}) + encode_record(2.5, b"xyz")
    line, rest = data.split(b"\n", 1)
    assert line == b'RELAY-CAPTURE 1 {"a":1}'
    assert rest == struct.pack("<dI", 2.5, 3) + b"xyz"


def test_round_trip_whole() -> None:
    header, records = read_capture(capture_bytes())
    assert header.version == 1 and header.meta == {"source": "tcp://127.0.0.1:7003"}
    assert [(r.t, r.data) for r in records] == RECORDS


def test_round_trip_byte_by_byte_and_in_random_chunks() -> None:
    data = capture_bytes()
    _, one = feed(data, [1] * len(data))
    rng = random.Random(5)
    sizes = []
    while sum(sizes) < len(data):
        sizes.append(rng.randint(1, 300))
    _, chunks = feed(data, sizes)
    assert [(r.t, r.data) for r in one] == RECORDS
    assert [(r.t, r.data) for r in chunks] == RECORDS


def test_break_records() -> None:
    data = (
        encode_header() + encode_record(1.0, b"ab") + encode_break(2.0) + encode_record(3.0, b"c")
    )
    _, records = read_capture(data)
    assert [r.is_break for r in records] == [False, True, False]
    assert records[1].data == b"" and records[1].t == 2.0


def test_empty_capture_has_a_header_and_no_records() -> None:
    header, records = read_capture(encode_header())
    assert header.meta == {} and records == []


def test_is_capture() -> None:
    assert is_capture(capture_bytes()[:14])
    assert not is_capture(b"Version\t1.0\n")
    assert not is_capture(b"RELAY-CAPTUR")


@pytest.mark.parametrize(
    ("data", "message", "offset"),
    [
        (b"", "ended before the header", 0),
        (b"RELAY-CAP", "ended before the header", 0),
        (b"Axis Neuron calc\n", "wrong magic", 0),
        (b"\xff\x88" + bytes(62), "wrong magic", 0),
        (b"RELAY-CAPTURE 2 {}\n", "version 2", 0),
        (b"RELAY-CAPTURE x {}\n", "without a version", 0),
        (b"RELAY-CAPTURE 1 {nope\n", "not JSON", 0),
        (b"RELAY-CAPTURE 1 [1, 2]\n", "not a JSON object", 0),
    ],
)
def test_bad_headers(data: bytes, message: str, offset: int) -> None:
    with pytest.raises(CaptureError, match=message) as info:
        read_capture(data)
    assert info.value.offset == offset


def test_header_line_without_end_is_refused_at_its_cap() -> None:
    reader = CaptureReader()
    with pytest.raises(CaptureError, match="header line longer"):
        reader.receive_data(b"RELAY-CAPTURE 1 " + b"x" * MAX_HEADER_BYTES)


def test_truncated_record_header() -> None:
    good = capture_bytes(RECORDS[:3])
    data = good + encode_record(9.0, b"abcdef")[:7]
    with pytest.raises(CaptureError, match="truncated record: 7 of 12 header bytes") as info:
        read_capture(data)
    assert info.value.offset == len(good)


def test_truncated_record_body_keeps_what_came_before() -> None:
    good = capture_bytes(RECORDS[:3])
    reader = CaptureReader()
    reader.receive_data(good + encode_record(9.0, b"abcdef")[:-2])
    records = [e for e in reader.events_received() if isinstance(e, CaptureRecord)]
    assert [(r.t, r.data) for r in records] == RECORDS[:3]
    with pytest.raises(CaptureError, match="truncated record: 4 of 6 bytes") as info:
        reader.receive_eof()
    assert info.value.offset == len(good)


def test_absurd_length_is_refused_at_once() -> None:
    good = capture_bytes(RECORDS[:2])
    reader = CaptureReader()
    with pytest.raises(CaptureError, match="absurd record length") as info:
        reader.receive_data(good + struct.pack("<dI", 5.0, MAX_RECORD_BYTES + 1) + b"x" * 10)
    assert info.value.offset == len(good)
    # what came before is still handed out; more data repeats the error
    assert len([e for e in reader.events_received() if isinstance(e, CaptureRecord)]) == 2
    with pytest.raises(CaptureError):
        reader.receive_data(b"more")


@pytest.mark.parametrize("t", [float("nan"), float("inf"), -1.0])
def test_bad_arrival_times(t: float) -> None:
    data = encode_header() + struct.pack("<dI", t, 1) + b"x"
    with pytest.raises(CaptureError, match="bad arrival time"):
        read_capture(data)
    with pytest.raises(ValueError, match="arrival time"):
        encode_record(t, b"x")


def test_writer_refuses_oversize_records() -> None:
    with pytest.raises(ValueError, match="at most"):
        encode_record(1.0, bytes(MAX_RECORD_BYTES + 1))


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=2000))
def test_arbitrary_bytes_after_a_header_never_raise_anything_but_capture_error(
    junk: bytes,
) -> None:
    reader = CaptureReader()
    try:
        reader.receive_data(encode_header() + junk)
        reader.receive_eof()
    except CaptureError:
        pass
    assert len(reader._buf) <= len(junk)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.floats(0, 2e9), st.binary(max_size=300)), max_size=20))
def test_any_records_round_trip(records: list[tuple[float, bytes]]) -> None:
    _, out = read_capture(capture_bytes(records))
    assert [(r.t, r.data) for r in out] == records
