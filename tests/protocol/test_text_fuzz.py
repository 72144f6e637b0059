"""Property tests for the string and auto decoders: arbitrary bytes never raise, never
grow the buffer past its cap, and frames after the noise are decoded."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from relay.protocol.auto import AutoDecoder
from relay.protocol.events import FrameReceived
from relay.protocol.text import TextDecoder
from tests.protocol.fixtures import make_spec
from tests.protocol.test_text import line

CAP = 32 * 1024
RNG = np.random.default_rng(7)
SPECS = [make_spec(RNG, 21) for _ in range(3)]
LINES = [line(s, end=" ||\n") for s in SPECS]
SETTINGS = settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
TEXTY = st.binary(max_size=3000) | st.text(
    alphabet="0123456789 .-+eE|\r\n\tnaifAvtr", max_size=3000
).map(str.encode)


def run(factory, data: bytes, cuts: list[int]) -> list[object]:
    dec = factory()
    events: list[object] = []
    pos = 0
    for cut in [*sorted(cuts), len(data)]:
        dec.receive_data(data[pos:cut])
        pos = max(pos, cut)
        assert dec.stats()["buffered_bytes"] <= CAP
        events.extend(dec.events_received())
    dec.receive_eof()
    events.extend(dec.events_received())
    assert dec.stats()["buffered_bytes"] == 0
    return events


@SETTINGS
@given(TEXTY, st.lists(st.integers(0, 3000), max_size=6))
def test_arbitrary_bytes_never_raise(data: bytes, cuts: list[int]) -> None:
    run(lambda: TextDecoder(max_buffer=CAP), data, cuts)
    run(lambda: AutoDecoder(max_buffer=CAP), data, cuts)


@SETTINGS
@given(
    TEXTY, st.lists(st.integers(0, 2), min_size=1, max_size=3), st.lists(st.integers(0, 30_000))
)
def test_frames_after_noise_are_decoded(noise: bytes, picks: list[int], cuts) -> None:
    # A terminator ends the noise: without one the first frame is part of the noise line.
    data = noise + b"\n" + b"".join(LINES[i] for i in picks)
    events = run(lambda: TextDecoder(max_buffer=CAP), data, cuts)
    got = [e.frame.data.tobytes() for e in events if isinstance(e, FrameReceived)]
    assert got[-len(picks) :] == [SPECS[i].data.tobytes() for i in picks]
