"""A relay behind its source: frames arrive several per read, read after read, and
up-to-date ``latest`` subscribers get only the newest of them, told in ``dropped`` how
many they missed, while ``sequential`` ones still get every frame, in order, from the
ring. One full read alone is a hiccup: every frame of it goes out."""

from __future__ import annotations

import pytest

from relay.protocol.binary import BinaryDecoder
from relay.sources.stream import SUPERSEDE_AFTER, SUPERSEDE_AT_ONCE
from tests.hub.frames import FedHub, MemorySink, frame_messages


def test_a_read_of_many_frames_sends_latest_subscribers_only_the_newest() -> None:
    relay = FedHub()
    latest, sequential = MemorySink(), MemorySink()
    h_latest = relay.hub.subscribe(relay.hub.parse("format=json"), latest)
    h_seq = relay.hub.subscribe(relay.hub.parse("format=json&policy=sequential"), sequential)
    relay.read(1)
    hiccup = relay.read(6)  # behind once: every frame goes out
    burst = relay.read(6)  # behind again: only the newest, live
    relay.read(1)
    got = frame_messages(latest)
    assert [m["frame"] for m in got] == [0, *hiccup, burst[-1], burst[-1] + 1]
    assert [m["dropped"] for m in got] == [0, 0, 0, 0, 0, 0, 0, 5, 0]
    # seq numbers stay those of the ring: the gap shows in seq as well
    assert [m["seq"] for m in got] == [0, 1, 2, 3, 4, 5, 6, 12, 13]
    seq = frame_messages(sequential)
    assert [m["frame"] for m in seq] == list(range(14))
    assert all(m["dropped"] == 0 for m in seq)
    assert relay.hub.writes.frames_shed == 5
    assert relay.counters.superseded == 5
    assert relay.counters.frames == 14  # every frame was decoded, counted and kept
    assert relay.hub.subscriber_statistics(h_latest).dropped == 5
    assert relay.hub.subscriber_statistics(h_latest).sent == 9
    assert relay.hub.subscriber_statistics(h_seq).dropped == 0
    assert relay.hub.subscriber_statistics(h_seq).sent == 14
    assert relay.hub.ring.latest() is not None and relay.hub.ring.latest().seq == 13  # type: ignore[union-attr]


def test_one_full_read_between_ordinary_ones_is_a_hiccup_and_loses_nothing() -> None:
    relay = FedHub()
    sink = MemorySink()
    relay.hub.subscribe(relay.hub.parse("format=json"), sink)
    sent: list[int] = []
    for _ in range(4):  # a stall of 10 frame intervals, four times, each after normal reads
        sent += relay.read(1) + relay.read(10) + relay.read(1)
    got = frame_messages(sink)
    assert [m["frame"] for m in got] == sent
    assert all(m["dropped"] == 0 for m in got)
    assert relay.counters.superseded == 0


def test_a_read_of_a_quarter_second_is_shed_at_once() -> None:
    relay = FedHub()
    sink = MemorySink()
    relay.hub.subscribe(relay.hub.parse("format=json"), sink)
    relay.read(1)
    burst = relay.read(SUPERSEDE_AT_ONCE)
    got = frame_messages(sink)
    assert [(m["frame"], m["dropped"]) for m in got] == [
        (0, 0),
        (burst[-1], SUPERSEDE_AT_ONCE - 1),
    ]


def test_a_few_frames_per_read_are_all_sent() -> None:
    relay = FedHub()
    sink = MemorySink()
    relay.hub.subscribe(relay.hub.parse("format=msgpack"), sink)
    for _ in range(5):
        relay.read(SUPERSEDE_AFTER - 1)
    got = frame_messages(sink)
    assert [m["frame"] for m in got] == list(range(5 * (SUPERSEDE_AFTER - 1)))
    assert all(m["dropped"] == 0 for m in got)
    assert relay.hub.writes.frames_shed == 0


def test_avatars_are_judged_apart() -> None:
    relay = FedHub()
    sink = MemorySink()
    relay.hub.subscribe(relay.hub.parse("format=json"), sink)
    relay.read(SUPERSEDE_AFTER, avatars=(0, 1))  # a hiccup: every frame
    sink.chunks.clear()
    relay.read(SUPERSEDE_AFTER, avatars=(0, 1))  # behind again
    got = frame_messages(sink)
    # the newest frame of each avatar; dropped counts what this subscriber's stream
    # missed since its previous message, over both avatars (as for a slow subscriber)
    last = 2 * SUPERSEDE_AFTER - 1
    assert [(m["avatar"], m["frame"]) for m in got] == [(0, last), (1, last)]
    skipped = SUPERSEDE_AFTER - 1
    assert [m["dropped"] for m in got] == [2 * skipped, 0]
    one = MemorySink()
    relay.hub.subscribe(relay.hub.parse("format=json&avatar=1"), one)
    relay.read(SUPERSEDE_AFTER, avatars=(0, 1))
    assert [(m["avatar"], m["frame"], m["dropped"]) for m in frame_messages(one)] == [
        (1, last + SUPERSEDE_AFTER, skipped)
    ]


def test_a_subscriber_that_also_cannot_write_is_told_every_frame_it_missed() -> None:
    relay = FedHub()
    fast, slow = MemorySink(), MemorySink()
    relay.hub.subscribe(relay.hub.parse("format=json"), fast)
    h_slow = relay.hub.subscribe(relay.hub.parse("format=json"), slow)
    relay.read(6)  # behind once: a hiccup, every frame
    slow.writable = False
    relay.read(6)  # five skipped, and the newest does not fit into slow's buffer
    slow.writable = True
    relay.read(1)
    assert [m["dropped"] for m in frame_messages(fast)] == [0] * 6 + [5, 0]
    got = frame_messages(slow)
    assert [m["frame"] for m in got] == [*range(6), 12]
    assert [m["dropped"] for m in got] == [0] * 6 + [6]
    assert relay.hub.subscriber_statistics(h_slow).dropped == 6
    assert relay.hub.writes.frames_dropped == 5 + 6


@pytest.mark.parametrize("options", ["format=binary", "format=json&rate=60"])
def test_binary_and_decimated_subscribers(options: str) -> None:
    relay = FedHub()
    sink = MemorySink()
    handle = relay.hub.subscribe(relay.hub.parse(options), sink)
    for _ in range(150):  # more than a second, so the 60 Hz grid settles
        relay.read(1)
    relay.read(8)  # behind once: a hiccup, every frame on the grid
    before = relay.hub.subscriber_statistics(handle).sent
    dropped = relay.hub.subscriber_statistics(handle).dropped
    relay.read(8)
    relay.read(1)
    stats = relay.hub.subscriber_statistics(handle)
    sent = stats.sent - before
    assert 1 <= sent <= 2  # the newest of the burst (if on the grid), then the next
    if options == "format=binary":
        assert stats.dropped - dropped == 7
        last = BinaryDecoder()
        last.receive_data(sink.chunks[-1])
        (ev,) = last.events_received()
        assert ev.frame.frame_index == relay.next - 1  # type: ignore[union-attr]
    else:
        assert stats.dropped - dropped in (3, 4)  # 8 frames at 120 Hz: 4 on the 60 Hz grid
