"""Frames of one read written together (``Hub.batch``): a relay behind its source sends
the frames that came in one read as one write per subscriber, each frame still its own
message of the transport's framing, every count (sent, bytes, dropped) as if they had
been written one by one."""

from __future__ import annotations

import msgpack
import orjson
import pytest

from relay import formats
from relay.hub import Subscriber
from tests.hub.frames import FedHub, MemorySink, frame_messages, make_frame


def tcp_messages(chunk: bytes, fmt: str) -> list[dict[str, object]]:
    """The messages in one write to a TCP subscriber: JSON lines or consecutive msgpack
    objects, nothing left over."""
    if fmt == "json":
        assert chunk.endswith(b"\n")
        return [orjson.loads(line) for line in chunk.split(b"\n")[:-1]]
    unpacker = msgpack.Unpacker()
    unpacker.feed(chunk)
    out = list(unpacker)
    assert unpacker.tell() == len(chunk)
    return out


def frame_writes(sink: MemorySink, fmt: str = "json") -> list[bytes]:
    """The writes that carried frames (not the hub's status messages)."""
    return [c for c in sink.chunks if tcp_messages(c, fmt)[0]["type"] == "frame"]


def frames_of(sink: MemorySink, fmt: str = "json") -> list[dict[str, object]]:
    return [m for chunk in frame_writes(sink, fmt) for m in tcp_messages(chunk, fmt)]


def stats(relay: FedHub, handle: Subscriber) -> tuple[int, int, int]:
    s = relay.hub.subscriber_statistics(handle)
    return s.sent, s.bytes, s.dropped


def blocked_for_a_read(relay: FedHub, sink: MemorySink, frames: int) -> None:
    """``sink``'s transport is over its bound for one read of ``frames`` frames."""
    sink.writable = False
    relay.read(frames)
    sink.writable = True


@pytest.mark.parametrize("fmt", ["json", "msgpack"])
def test_the_frames_of_one_read_go_out_in_one_write_each_its_own_message(fmt: str) -> None:
    relay = FedHub()
    sink = MemorySink(formats.TCP)
    handle = relay.hub.subscribe(relay.hub.parse(f"format={fmt}"), sink)
    relay.read(1)
    relay.read(4)
    relay.read(1)
    assert [len(tcp_messages(chunk, fmt)) for chunk in frame_writes(sink, fmt)] == [1, 4, 1]
    got = frames_of(sink, fmt)
    assert [m["frame"] for m in got] == list(range(6))
    assert [m["seq"] for m in got] == list(range(6))
    assert all(m["dropped"] == 0 for m in got)
    assert stats(relay, handle) == (6, sum(map(len, frame_writes(sink, fmt))), 0)
    assert relay.hub.writes.frames_sent == 6
    assert relay.hub.writes.batched_writes == 1
    assert relay.hub.writes.frames_shed == 0


def test_every_group_gets_its_own_frames_joined() -> None:
    """Two variants and a 60 Hz gate: each group's write holds exactly the frames its
    gate passed, rendered for its variant."""
    relay = FedHub()
    native, unity, half = MemorySink(formats.TCP), MemorySink(formats.TCP), MemorySink(formats.TCP)
    relay.hub.subscribe(relay.hub.parse("format=json&fields=position"), native)
    relay.hub.subscribe(relay.hub.parse("format=json&fields=position&coords=unity"), unity)
    relay.hub.subscribe(relay.hub.parse("format=json&fields=position&rate=60"), half)
    for _ in range(150):  # more than a second, so the 60 Hz grid settles
        relay.read(1)
    for sink in (native, unity, half):
        sink.chunks.clear()
    burst = relay.read(4)
    assert [m["frame"] for m in frames_of(native)] == burst
    assert [m["frame"] for m in frames_of(unity)] == burst
    assert len(frame_writes(native)) == len(frame_writes(unity)) == 1
    n, u = frames_of(native), frames_of(unity)
    for a, b in zip(n, u, strict=True):
        assert a["position"] != b["position"]  # each its own contract
    halves = [m["frame"] for m in frames_of(half)]
    assert len(frame_writes(half)) == 1
    assert halves == [i for i in burst if i % 2 == 0]  # the first of each 2-frame cell


def test_a_sink_without_a_byte_stream_still_gets_one_write_per_message() -> None:
    relay = FedHub()
    raw = MemorySink()  # no framing: each write is one message
    relay.hub.subscribe(relay.hub.parse("format=json"), raw)
    relay.read(3)
    assert [m["frame"] for m in frame_messages(raw)] == [0, 1, 2]  # one per write
    assert relay.hub.writes.batched_writes == 0


def test_single_frame_reads_are_never_held() -> None:
    relay = FedHub()
    sink = MemorySink(formats.TCP)
    relay.hub.subscribe(relay.hub.parse("format=json"), sink)
    for _ in range(5):
        relay.read(1)
    assert [len(tcp_messages(c, "json")) for c in frame_writes(sink)] == [1] * 5
    assert relay.hub.writes.batched_writes == 0


def test_a_latest_subscriber_that_cannot_take_the_write_is_told_all_it_missed() -> None:
    relay = FedHub()
    fast, slow = MemorySink(formats.TCP), MemorySink(formats.TCP)
    h_fast = relay.hub.subscribe(relay.hub.parse("format=json"), fast)
    h_slow = relay.hub.subscribe(relay.hub.parse("format=json"), slow)
    relay.read(1)
    blocked_for_a_read(relay, slow, 3)
    relay.read(1)
    assert [m["frame"] for m in frames_of(fast)] == [0, 1, 2, 3, 4]
    got = frames_of(slow)
    assert [m["frame"] for m in got] == [0, 4]
    assert [m["dropped"] for m in got] == [0, 3]
    assert stats(relay, h_slow) == (2, sum(map(len, frame_writes(slow))), 3)
    assert stats(relay, h_fast) == (5, sum(map(len, frame_writes(fast))), 0)


def test_a_skipping_subscriber_that_recovers_in_a_read_gets_its_newest_frame() -> None:
    """As between reads, a latest subscriber that can write again gets the newest frame,
    told how many it missed, and is up to date from the next write on."""
    relay = FedHub()
    fast, slow = MemorySink(formats.TCP), MemorySink(formats.TCP)
    relay.hub.subscribe(relay.hub.parse("format=json"), fast)
    h_slow = relay.hub.subscribe(relay.hub.parse("format=json"), slow)
    relay.read(1)
    blocked_for_a_read(relay, slow, 3)
    relay.read(3)
    relay.read(2)
    got = frames_of(slow)
    assert [(m["frame"], m["dropped"]) for m in got] == [(0, 0), (6, 5), (7, 0), (8, 0)]
    assert stats(relay, h_slow) == (4, sum(map(len, frame_writes(slow))), 5)
    assert [m["frame"] for m in frames_of(fast)] == list(range(9))


def test_a_sequential_subscriber_that_cannot_take_the_write_gets_every_frame_later() -> None:
    relay = FedHub()
    sink = MemorySink(formats.TCP)
    handle = relay.hub.subscribe(relay.hub.parse("format=json&policy=sequential"), sink)
    relay.read(1)
    blocked_for_a_read(relay, sink, 3)
    relay.read(2)
    relay.read(1)
    got = frames_of(sink)
    assert [m["frame"] for m in got] == list(range(7))
    assert all(m["dropped"] == 0 for m in got)
    assert stats(relay, handle) == (7, sum(map(len, frame_writes(sink))), 0)


def test_frames_held_before_a_skipped_one_still_reach_sequential_subscribers() -> None:
    """One read: a frame of avatar 1, then six of avatar 0 (five of them skipped for
    latest subscribers). The held frame of avatar 1 must reach the sequential subscriber
    before it continues from the ring at the first skipped frame."""
    relay = FedHub()
    latest, sequential = MemorySink(formats.TCP), MemorySink(formats.TCP)
    relay.hub.subscribe(relay.hub.parse("format=json"), latest)
    relay.hub.subscribe(relay.hub.parse("format=json&policy=sequential"), sequential)
    relay.read(1, avatars=(0, 1))
    chunk = make_frame(1, avatar=1, bones=21)[1]
    chunk += b"".join(make_frame(i, avatar=0, bones=21)[1] for i in range(1, 7))
    # a read as full before it, of another avatar (left out below): this one is behind
    relay.feed(b"".join(make_frame(i, avatar=2, bones=21)[1] for i in range(6)), 0)
    relay.feed(chunk, 6)
    relay.next = 7
    relay.read(1, avatars=(0, 1))
    order = [(0, 0), (1, 0), (1, 1), *((0, i) for i in range(1, 7)), (0, 7), (1, 7)]
    seq = [m for m in frames_of(sequential) if m["avatar"] != 2]
    assert [(m["avatar"], m["frame"]) for m in seq] == order
    for avatar, count in ((0, 8), (1, 3)):  # seq counts per avatar, with no gap
        assert [m["seq"] for m in seq if m["avatar"] == avatar] == list(range(count))
    assert all(m["dropped"] == 0 for m in seq)
    got = [m for m in frames_of(latest) if m["avatar"] != 2]
    assert [(m["avatar"], m["frame"], m["dropped"]) for m in got] == [
        (0, 0, 0),
        (1, 0, 0),
        (1, 1, 0),
        (0, 6, 5),
        (0, 7, 0),
        (1, 7, 0),
    ]
    assert relay.hub.writes.frames_shed == 5


def test_a_batch_that_fails_part_way_still_writes_what_it_held() -> None:
    relay = FedHub()
    sink = MemorySink(formats.TCP)
    relay.hub.subscribe(relay.hub.parse("format=json"), sink)
    frames = [make_frame(i, bones=21) for i in range(3)]

    def a_read_that_fails() -> None:
        with relay.hub.batch():
            for frame, raw in frames[:2]:
                relay.hub.publish(frame, raw, relay.clock.now, "binary")
            raise RuntimeError("the source failed mid-read")

    with pytest.raises(RuntimeError, match="mid-read"):
        a_read_that_fails()
    assert [m["frame"] for m in frames_of(sink)] == [0, 1]
    with relay.hub.batch(), relay.hub.batch():  # nested: written when the outer ends
        relay.hub.publish(*frames[2], relay.clock.now, "binary")
        assert [m["frame"] for m in frames_of(sink)] == [0, 1]
    assert [m["frame"] for m in frames_of(sink)] == [0, 1, 2]
    assert len(frame_writes(sink)) == 2
