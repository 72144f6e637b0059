"""AutoDecoder: binary or text from the first bytes."""

from __future__ import annotations

import numpy as np
import pytest

from relay.protocol.auto import AutoDecoder, sniff
from relay.protocol.binary import BinaryDecoder
from relay.protocol.text import TextDecoder
from tests.protocol.fixtures import (
    GUIDE_PAIR,
    build_binary,
    describe,
    feed_all,
    frames,
    garbage,
    make_spec,
)
from tests.protocol.test_text import line


@pytest.mark.parametrize("pair", ["calc", "guide"])
def test_binary_stream_is_detected(pair) -> None:
    rng = np.random.default_rng(1)
    raws = [
        build_binary(make_spec(rng, 59, **({"pair": GUIDE_PAIR} if pair == "guide" else {})))
        for _ in range(3)
    ]
    stream = b"".join(raws)
    events, dec = feed_all(AutoDecoder, stream)
    assert dec.kind == "binary" and dec.stats()["wire"] == "binary"
    assert isinstance(dec.decoder, BinaryDecoder)
    assert [e.raw for e in frames(events)] == raws


def test_binary_joined_mid_frame_is_still_binary() -> None:
    rng = np.random.default_rng(2)
    raws = [build_binary(make_spec(rng, 21)) for _ in range(3)]
    stream = raws[0][500:] + raws[1] + raws[2]
    events, dec = feed_all(AutoDecoder, stream)
    assert dec.kind == "binary"
    assert describe(events)[1:] == [("frame", r, "after-body") for r in raws[1:]]


@pytest.mark.parametrize("prefix", ["index-name", "bare"])
def test_text_stream_is_detected(prefix) -> None:
    rng = np.random.default_rng(3)
    specs = [make_spec(rng, 21) for _ in range(3)]
    stream = b"".join(line(s, prefix=prefix, end="\n") for s in specs)
    events, dec = feed_all(AutoDecoder, stream)
    assert dec.kind == "text" and isinstance(dec.decoder, TextDecoder)
    fs = frames(events)
    assert len(fs) == 3
    assert all(np.array_equal(e.frame.data, s.data) for e, s in zip(fs, specs, strict=True))


def test_sniff_rules() -> None:
    assert sniff(b"\xff") == "binary"
    assert sniff(b"0 Avatar") is None
    assert sniff(b"0 Avatar\n") == "text"
    assert sniff(b"1 " * 40) == "text"
    assert sniff(b"0 Avatar", eof=True) == "text"
    assert sniff(garbage(np.random.default_rng(4), 200)) == "binary"
    assert sniff(b"") is None


def test_nothing_arrives() -> None:
    dec = AutoDecoder()
    dec.receive_eof()
    assert dec.kind is None and dec.events_received() == []
    assert dec.stats()["frames"] == 0
    with pytest.raises(RuntimeError):
        dec.receive_data(b"x")


def test_options_are_checked_up_front_and_passed_on() -> None:
    with pytest.raises(ValueError, match="contacts"):
        AutoDecoder(contacts="sideways")
    rng = np.random.default_rng(5)
    raw = build_binary(make_spec(rng, 59, placement="end"))
    events, dec = feed_all(lambda: AutoDecoder(contacts="end"), raw, bytewise=False)
    assert len(frames(events)) == 1
    assert dec.stats()["contact_placement_source"] == "forced"
    assert dec.contact_placement == "end"
