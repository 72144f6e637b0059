"""The binary Calc decoder against calc-stream.md sections 2-3 and 8.

Every stream is fed whole, one byte at a time and in random splits (``feed_all``), and the
three must give the same events.
"""

from __future__ import annotations

import struct

import numpy as np
import pytest

from relay.model import Frame, Tokens
from relay.protocol.binary import BinaryDecoder, encode_frame
from relay.protocol.events import BytesDiscarded, FrameReceived
from tests.protocol.fixtures import (
    CALC_PAIR,
    GUIDE_PAIR,
    Spec,
    build_binary,
    build_bvh,
    describe,
    discards,
    feed_all,
    frames,
    garbage,
    make_spec,
)


def check_frame(ev: FrameReceived, spec: Spec, raw: bytes) -> None:
    f = ev.frame
    assert ev.raw == raw
    assert f.n_bones == spec.data.shape[0]
    assert f.data.dtype == np.float32
    assert np.array_equal(f.data, spec.data)
    assert f.contacts == (float(spec.contacts[0]), float(spec.contacts[1]))
    assert f.avatar == spec.avatar
    assert f.name == spec.name.decode()
    assert f.frame_index == spec.frame_index
    assert f.version == spec.version
    assert f.tokens == (Tokens.CALC if spec.pair == CALC_PAIR else Tokens.GUIDE)
    assert f.reserved == spec.reserved
    if spec.data.shape[0] > 21:
        assert f.contact_placement == spec.placement
    assert encode_frame(f) == raw
    assert not f.data.flags.writeable


@pytest.mark.parametrize("pair", [CALC_PAIR, GUIDE_PAIR], ids=["88FF", "DDFF"])
@pytest.mark.parametrize("n", [21, 59])
@pytest.mark.parametrize("placement", ["after-body", "end"])
def test_every_accepted_form_decodes_to_its_values(pair, n, placement) -> None:
    rng = np.random.default_rng(n + pair[0] + len(placement))
    specs = [make_spec(rng, n, pair=pair, placement=placement) for _ in range(4)]
    raws = [build_binary(s) for s in specs]
    events, dec = feed_all(BinaryDecoder, b"".join(raws))
    assert len(events) == 4
    for ev, spec, raw in zip(events, specs, raws, strict=True):
        assert isinstance(ev, FrameReceived)
        check_frame(ev, spec, raw)
    st = dec.stats()
    assert st["frames"] == 4 and st["discarded_bytes_total"] == 0
    if n > 21:
        assert st["contact_placement"] == placement
        assert st["contact_placement_source"] == "detected"


@pytest.mark.parametrize("placement", ["after-body", "end"])
def test_forced_placement_is_used_and_reported(placement) -> None:
    rng = np.random.default_rng(3)
    spec = make_spec(rng, 59, placement=placement)
    raw = build_binary(spec)
    events, dec = feed_all(lambda: BinaryDecoder(contacts=placement), raw)
    check_frame(frames(events)[0], spec, raw)
    assert dec.stats()["contact_placement_source"] == "forced"
    other = "end" if placement == "after-body" else "after-body"
    events, dec = feed_all(lambda: BinaryDecoder(contacts=other), raw, bytewise=False)
    assert frames(events) == []
    assert describe(events) == [("discard", len(raw), "implausible")]


def test_mixed_avatars_and_bone_counts_interleave() -> None:
    rng = np.random.default_rng(4)
    specs = [
        make_spec(rng, 21 if i % 3 == 0 else 59, avatar=i % 2, name=b"Actor%d" % (i % 2))
        for i in range(9)
    ]
    raws = [build_binary(s) for s in specs]
    events, _ = feed_all(BinaryDecoder, b"".join(raws))
    assert len(events) == 9
    for ev, spec, raw in zip(events, specs, raws, strict=True):
        check_frame(ev, spec, raw)  # type: ignore[arg-type]


def test_contacts_keep_exact_float_bits() -> None:
    rng = np.random.default_rng(5)
    spec = make_spec(rng, 59)
    spec.contacts = np.array([np.float32(1e-45), -0.0], dtype=np.float32)  # denormal, -0
    raw = build_binary(spec)
    (ev,) = frames(feed_all(BinaryDecoder, raw)[0])
    assert encode_frame(ev.frame) == raw
    assert str(ev.frame.contacts[1]) == "-0.0"


def test_encode_frame_of_a_built_frame_matches_layout() -> None:
    rng = np.random.default_rng(6)
    spec = make_spec(rng, 59, placement="end")
    frame = Frame(
        avatar=spec.avatar,
        name=spec.name.decode(),
        frame_index=spec.frame_index,
        data=spec.data,
        contacts=(float(spec.contacts[0]), float(spec.contacts[1])),
        version=spec.version,
        tokens=Tokens.CALC,
        contact_placement="end",
        name_field=spec.name_field,
        reserved=spec.reserved,
    )
    assert encode_frame(frame) == build_binary(spec)


def test_garbage_before_between_and_after_frames() -> None:
    rng = np.random.default_rng(7)
    specs = [make_spec(rng, 59) for _ in range(3)]
    raws = [build_binary(s) for s in specs]
    g = [garbage(rng, k) for k in (17, 1, 333, 5)]
    stream = g[0] + raws[0] + g[1] + raws[1] + g[2] + raws[2] + g[3]
    events, dec = feed_all(BinaryDecoder, stream)
    assert describe(events) == [
        ("discard", 17, "garbage"),
        ("frame", raws[0], "after-body"),
        ("discard", 1, "garbage"),
        ("frame", raws[1], "after-body"),
        ("discard", 333, "garbage"),
        ("frame", raws[2], "after-body"),
        ("discard", 5, "garbage"),
    ]
    st = dec.stats()
    assert st["discarded_runs"] == {"garbage": 4}
    assert st["discarded_bytes"] == {"garbage": 356}
    assert st["resyncs"] == 3
    assert st["bytes_in"] == len(stream)
    assert st["buffered_bytes"] == 0


@pytest.mark.parametrize("keep", [0, 1, 2, 10, 63, 64, 65, 500, 3000, 3847])
def test_truncated_frame_followed_by_valid_ones(keep) -> None:
    rng = np.random.default_rng(keep)
    specs = [make_spec(rng, 59) for _ in range(3)]
    raws = [build_binary(s) for s in specs]
    cut = raws[0][:keep]
    stream = cut + raws[1] + raws[2]
    events, _ = feed_all(BinaryDecoder, stream)
    expect = [("frame", raws[1], "after-body"), ("frame", raws[2], "after-body")]
    if keep:
        # a cut header cannot be told from noise: its end token is missing
        reason = "truncated" if keep >= 64 else "garbage"
        expect.insert(0, ("discard", keep, reason))
    assert describe(events) == expect
    for ev, spec, raw in zip(frames(events), specs[1:], raws[1:], strict=True):
        check_frame(ev, spec, raw)


def test_truncated_frame_at_end_of_stream() -> None:
    rng = np.random.default_rng(8)
    raws = [build_binary(make_spec(rng, 21)) for _ in range(2)]
    stream = raws[0] + raws[1][:-7]
    events, dec = feed_all(BinaryDecoder, stream)
    assert describe(events) == [
        ("frame", raws[0], "after-body"),
        ("discard", len(raws[1]) - 7, "truncated"),
    ]
    assert dec.stats()["buffered_bytes"] == 0


def test_frame_missing_bytes_in_the_middle_is_not_let_through() -> None:
    """A frame that lost 40 bytes in the middle (UDP) swallows the next frame's head:
    the inner header shows it, and only its own bytes are lost."""
    rng = np.random.default_rng(9)
    raws = [build_binary(make_spec(rng, 59)) for _ in range(3)]
    hurt = raws[0][:2000] + raws[0][2040:]
    events, _ = feed_all(BinaryDecoder, hurt + raws[1] + raws[2])
    assert describe(events) == [
        ("discard", len(hurt), "truncated"),
        ("frame", raws[1], "after-body"),
        ("frame", raws[2], "after-body"),
    ]


@pytest.mark.parametrize("count", [0, 1, 337, 339, 945, 947, 2**31, 2**32 - 1, 16 * 200 + 2])
def test_bad_data_count_costs_only_its_bytes(count) -> None:
    rng = np.random.default_rng(10)
    specs = [make_spec(rng, 59) for _ in range(2)]
    bad = build_binary(specs[0], data_count=count)
    good = build_binary(specs[1])
    events, dec = feed_all(BinaryDecoder, bad + good)
    assert describe(events) == [("discard", len(bad), "bad-count"), ("frame", good, "after-body")]
    assert dec.stats()["buffer_peak"] <= dec.stats()["max_buffer"]


def test_ceiling_and_extra_layout() -> None:
    rng = np.random.default_rng(11)
    spec = make_spec(rng, 30, placement="end")
    raw = build_binary(spec)
    events, _ = feed_all(BinaryDecoder, raw, bytewise=False)
    assert describe(events) == [("discard", len(raw), "bad-count")]
    events, _ = feed_all(lambda: BinaryDecoder(bone_counts=(30,)), raw, bytewise=False)
    check_frame(frames(events)[0], spec, raw)
    # An extra layout: 21 bones, contacts, then 3 more floats kept verbatim.
    spec21 = make_spec(rng, 21)
    extra = np.array([1.5, -2.0, 3.25], dtype="<f4").tobytes()
    raw = build_binary(spec21, data_count=16 * 21 + 5) + extra
    events, _ = feed_all(lambda: BinaryDecoder(extra_layouts={16 * 21 + 5: 21}), raw)
    (ev,) = frames(events)
    assert np.array_equal(ev.frame.data, spec21.data)
    assert ev.frame.extra == extra and encode_frame(ev.frame) == raw
    with pytest.raises(ValueError, match="max_data_count"):
        BinaryDecoder(bone_counts=(300,))
    with pytest.raises(ValueError, match="max_buffer"):
        BinaryDecoder(max_buffer=1000)
    with pytest.raises(ValueError, match="contacts"):
        BinaryDecoder(contacts="middle")  # type: ignore[arg-type]


@pytest.mark.parametrize("where", ["start", "end", "both-wrong-pair"])
def test_flipped_token(where) -> None:
    rng = np.random.default_rng(12)
    raws = [build_binary(make_spec(rng, 59)) for _ in range(3)]
    bad = bytearray(raws[1])
    if where == "start":
        bad[1] ^= 0x01
    elif where == "end":
        bad[63] ^= 0x10
    else:  # a Calc start token with the guide's end token is no header
        bad[62:64] = struct.pack("<H", 0xEEFF)
    events, _ = feed_all(BinaryDecoder, raws[0] + bytes(bad) + raws[2])
    assert describe(events) == [
        ("frame", raws[0], "after-body"),
        ("discard", len(bad), "garbage"),
        ("frame", raws[2], "after-body"),
    ]


def test_frame_spliced_into_another() -> None:
    rng = np.random.default_rng(13)
    a, b, c = (build_binary(make_spec(rng, 59)) for _ in range(3))
    stream = a[:1000] + b + a[1000:] + c
    events, dec = feed_all(BinaryDecoder, stream)
    assert describe(events) == [
        ("discard", 1000, "truncated"),
        ("frame", b, "after-body"),
        ("discard", len(a) - 1000, "garbage"),
        ("frame", c, "after-body"),
    ]
    assert dec.stats()["resyncs"] == 2


def test_bvh_frames_are_discarded_with_their_own_reason() -> None:
    rng = np.random.default_rng(14)
    calc = [build_binary(make_spec(rng, 59, pair=GUIDE_PAIR)) for _ in range(2)]
    bvh = [
        build_bvh(rng, 180),
        build_bvh(rng, 186, flags=b"\x00\x00"),
        build_bvh(rng, 354, flags=b"\x01\x01"),
        build_bvh(rng, 360),
    ]
    stream = bvh[0] + calc[0] + bvh[1] + bvh[2] + calc[1] + bvh[3]
    events, dec = feed_all(BinaryDecoder, stream)
    assert describe(events) == [
        ("discard", len(bvh[0]), "bvh"),
        ("frame", calc[0], "after-body"),
        ("discard", len(bvh[1]) + len(bvh[2]), "bvh"),
        ("frame", calc[1], "after-body"),
        ("discard", len(bvh[3]), "bvh"),
    ]
    assert dec.stats()["discarded_runs"] == {"bvh": 3}


@pytest.mark.parametrize("bad", ["nan", "inf", "quat", "contact-nan"])
def test_implausible_frames_are_discarded(bad) -> None:
    rng = np.random.default_rng(15)
    specs = [make_spec(rng, 59) for _ in range(3)]
    if bad == "nan":
        specs[1].data[5, 2] = np.nan
    elif bad == "inf":
        specs[1].data[40, 12] = -np.inf
    elif bad == "quat":
        specs[1].data[30, 6:10] *= 1.2
    else:
        specs[1].contacts[0] = np.nan
    raws = [build_binary(s) for s in specs]
    events, dec = feed_all(BinaryDecoder, b"".join(raws), bytewise=False)
    assert describe(events) == [
        ("frame", raws[0], "after-body"),
        ("discard", len(raws[1]), "implausible"),
        ("frame", raws[2], "after-body"),
    ]
    assert dec.stats()["discarded_runs"] == {"implausible": 1}


def test_quaternion_tolerance_is_configurable() -> None:
    rng = np.random.default_rng(16)
    spec = make_spec(rng, 21)
    spec.data[3, 6:10] *= 1.004  # |q|^2 off by 0.008
    raw = build_binary(spec)
    assert frames(feed_all(BinaryDecoder, raw, bytewise=False)[0])
    strict = feed_all(lambda: BinaryDecoder(quat_tolerance=1e-3), raw, bytewise=False)[0]
    assert describe(strict) == [("discard", len(raw), "implausible")]


def test_one_discard_event_per_run_and_long_runs_are_reported_in_pieces() -> None:
    rng = np.random.default_rng(17)
    good = build_binary(make_spec(rng, 21))
    noise = garbage(rng, 10_000)
    events, _ = feed_all(lambda: BinaryDecoder(max_run=4096), noise + good, bytewise=False)
    assert describe(events) == [
        ("discard", 4096, "garbage"),
        ("discard", 4096, "garbage"),
        ("discard", 10_000 - 8192, "garbage"),
        ("frame", good, "after-body"),
    ]


def test_buffer_never_exceeds_its_cap() -> None:
    rng = np.random.default_rng(18)
    cap = 2 * (64 + 4 * 946) + 128
    raws = [build_binary(make_spec(rng, 59)) for _ in range(40)]
    stream = b"".join(r + garbage(rng, int(rng.integers(0, 300))) for r in raws)
    dec = BinaryDecoder(max_buffer=cap)
    got = 0
    for i in range(0, len(stream), 50_000):  # chunks far larger than the cap
        dec.receive_data(stream[i : i + 50_000])
        got += len(frames(dec.events_received()))
        assert dec.stats()["buffered_bytes"] <= cap
    dec.receive_eof()
    got += len(frames(dec.events_received()))
    assert got == 40
    assert dec.stats()["buffer_peak"] <= cap


def test_ambiguous_frames_before_detection() -> None:
    """A still pose (zero velocity, identity rotations) fits both contact placements;
    detection waits for a frame that fits only one, and every frame still round-trips."""
    rng = np.random.default_rng(19)
    still = make_spec(rng, 59, placement="end")
    still.data[:] = 0
    still.data[:, 6] = 1
    moving = make_spec(rng, 59, placement="end")
    raws = [build_binary(still), build_binary(moving)]
    events, dec = feed_all(BinaryDecoder, b"".join(raws))
    fs = frames(events)
    assert len(fs) == 2
    assert all(encode_frame(ev.frame) == raw for ev, raw in zip(fs, raws, strict=True))
    assert fs[1].frame.contact_placement == "end"
    assert dec.stats()["contact_placement"] == "end"


def test_misuse_raises_and_bad_bytes_do_not() -> None:
    dec = BinaryDecoder()
    dec.receive_data(b"\xff\x88" * 1000)
    dec.receive_eof()
    assert sum(e.count for e in dec.events_received() if isinstance(e, BytesDiscarded)) == 2000
    with pytest.raises(RuntimeError):
        dec.receive_data(b"x")


def test_events_are_returned_once() -> None:
    rng = np.random.default_rng(20)
    dec = BinaryDecoder()
    dec.receive_data(build_binary(make_spec(rng, 21)))
    assert len(dec.events_received()) == 1
    assert dec.events_received() == []


def test_discards_helper_counts() -> None:
    rng = np.random.default_rng(21)
    raw = build_binary(make_spec(rng, 21))
    events, _ = feed_all(BinaryDecoder, garbage(rng, 9) + raw)
    assert [d.count for d in discards(events)] == [9]


def test_a_frame_is_emitted_by_the_call_that_completes_it() -> None:
    """Live TCP delivers one frame per read: waiting for the next one would add a frame
    interval of latency. Only a frame whose tail could start a header may wait."""
    rng = np.random.default_rng(22)
    raws = [build_binary(make_spec(rng, 59)) for _ in range(300)]
    dec = BinaryDecoder()
    immediate = 0
    got = []
    for raw in raws:
        dec.receive_data(raw)
        events = frames(dec.events_received())
        immediate += bool(events) and events[-1].raw == raw
        got.extend(e.raw for e in events)
    dec.receive_eof()
    got.extend(e.raw for e in frames(dec.events_received()))
    assert got == raws
    assert immediate >= 295


def test_max_frame_bytes_is_the_ceiling_as_a_length() -> None:
    rng = np.random.default_rng(23)
    raw59 = build_binary(make_spec(rng, 59))
    raw21 = build_binary(make_spec(rng, 21))
    with pytest.raises(ValueError, match="max_data_count"):
        BinaryDecoder(max_frame_bytes=len(raw59) - 1)
    dec = lambda: BinaryDecoder(bone_counts=(21,), max_frame_bytes=len(raw21))  # noqa: E731
    events, _ = feed_all(dec, raw59 + raw21, bytewise=False)
    assert describe(events) == [
        ("discard", len(raw59), "bad-count"),
        ("frame", raw21, "after-body"),
    ]
