"""Property tests: arbitrary and mutated byte streams (architecture.md, tests)."""

from __future__ import annotations

import itertools

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from relay.protocol.binary import BinaryDecoder
from relay.protocol.events import BytesDiscarded, FrameReceived
from tests.protocol.fixtures import build_binary, make_spec

CAP = 2 * (64 + 4 * 946) + 128
RNG = np.random.default_rng(99)
FRAMES = [build_binary(make_spec(RNG, 59 if i % 2 else 21)) for i in range(6)]
SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def run(stream: bytes, cuts: list[int]) -> tuple[list[object], BinaryDecoder]:
    dec = BinaryDecoder(max_buffer=CAP)
    events: list[object] = []
    pos = 0
    for cut in [*sorted(cuts), len(stream)]:
        dec.receive_data(stream[pos:cut])
        pos = max(pos, cut)
        assert dec.stats()["buffered_bytes"] <= CAP
        events.extend(dec.events_received())
    dec.receive_eof()
    events.extend(dec.events_received())
    st_ = dec.stats()
    assert st_["buffer_peak"] <= CAP and st_["buffered_bytes"] == 0
    accounted = sum(e.count for e in events if isinstance(e, BytesDiscarded)) + sum(
        len(e.raw) for e in events if isinstance(e, FrameReceived)
    )
    assert accounted == len(stream)  # every byte is a frame or discarded, once
    # no two discard events in a row: one event per bad run
    kinds = [type(e) for e in events]
    assert all(
        not (a is BytesDiscarded and b is BytesDiscarded) for a, b in itertools.pairwise(kinds)
    )
    return events, dec


@SETTINGS
@given(st.binary(max_size=20_000), st.lists(st.integers(0, 20_000), max_size=8))
def test_arbitrary_bytes_never_raise_nor_exceed_the_cap(data: bytes, cuts: list[int]) -> None:
    run(data, cuts)


@SETTINGS
@given(
    st.binary(max_size=3000),
    st.lists(st.sampled_from(range(len(FRAMES))), min_size=1, max_size=5),
    st.lists(st.integers(0, 30_000), max_size=6),
)
def test_every_frame_after_garbage_is_decoded(junk: bytes, picks: list[int], cuts) -> None:
    good = [FRAMES[i] for i in picks]
    events, _ = run(junk + b"".join(good), cuts)
    raws = [e.raw for e in events if isinstance(e, FrameReceived)]
    assert raws[-len(good) :] == good


@SETTINGS
@given(
    st.lists(st.sampled_from(range(len(FRAMES))), min_size=2, max_size=6),
    st.lists(
        st.tuples(
            st.sampled_from(["set", "insert", "delete"]), st.floats(0, 1), st.integers(0, 255)
        ),
        min_size=1,
        max_size=4,
    ),
    st.lists(st.integers(0, 30_000), max_size=6),
)
def test_mutated_streams_keep_every_untouched_frame(picks, mutations, cuts) -> None:
    good = [FRAMES[i] for i in picks]
    starts = np.cumsum([0, *map(len, good)])
    stream = bytearray(b"".join(good))
    touched: set[int] = set()
    # apply mutations from the end so that earlier offsets stay valid
    offs = sorted(
        ((int(f * (len(stream) - 1)), kind, v) for kind, f, v in mutations), reverse=True
    )
    for off0, kind, value in offs:
        off = min(off0, len(stream) - 1)
        touched.add(int(np.searchsorted(starts, off, side="right")) - 1)
        if kind == "set":
            stream[off] = value if stream[off] != value else value ^ 1
        elif kind == "insert":
            stream.insert(off, value)
        else:
            del stream[off]
    events, _ = run(bytes(stream), cuts)
    raws = [e.raw for e in events if isinstance(e, FrameReceived)]
    untouched = [g for i, g in enumerate(good) if i not in touched]
    it = iter(raws)
    assert all(any(r == g for r in it) for g in untouched)  # in order, as a subsequence
