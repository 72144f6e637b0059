"""udp:// with real datagrams on 127.0.0.1."""

from __future__ import annotations

import asyncio
import socket

from relay.sources.factory import source_from_url
from relay.sources.udp import UdpSource

from .standins import (
    RecordingSink,
    frame_bytes,
    run_source,
    started_udp,
    stop,
    udp_sender,
    wait_until,
)

GARBAGE = bytes(range(1, 250)) * 4


async def test_one_frame_per_datagram() -> None:
    sink = RecordingSink()
    source, task, addr = await started_udp("udp://127.0.0.1:0?format=binary", sink)
    with udp_sender() as s:
        for i in range(20):
            s.sendto(frame_bytes(i), addr)
        await sink.wait_frames(20)
    await stop(task)
    assert sink.indices == list(range(20))
    assert all(
        p.raw == frame_bytes(p.frame.frame_index) and p.wire == "binary" for p in sink.frames
    )
    stats = source.statistics()
    assert stats["kind"] == "udp" and stats["datagrams"] == 20 and stats["frames"] == 20


async def test_frames_split_1024_then_the_rest_are_reassembled() -> None:
    """Axis Neuron on macOS: a 59-bone frame (3,848 bytes) as 1024 bytes, then the rest."""
    sink = RecordingSink()
    source, task, addr = await started_udp("udp://127.0.0.1:0", sink)
    frames = [frame_bytes(i, bones=59) for i in range(30)]
    assert len(frames[0]) == 3848
    with udp_sender() as s:
        for f in frames:
            s.sendto(f[:1024], addr)
            s.sendto(f[1024:], addr)
            await asyncio.sleep(0.001)
        await sink.wait_frames(30)
    await stop(task)
    assert sink.indices == list(range(30))
    assert [p.raw for p in sink.frames] == frames
    assert sink.frames[0].frame.n_bones == 59
    assert source.datagrams == 60
    assert sink.discarded == []


async def test_interleaved_senders_each_get_their_own_decoder() -> None:
    """Two senders whose split frames interleave: one shared byte stream would cut both."""
    sink = RecordingSink()
    source, task, addr = await started_udp("udp://127.0.0.1:0", sink)
    with udp_sender() as a, udp_sender() as b:
        for i in range(10):
            fa = frame_bytes(i, bones=59, avatar=0, name="A")
            fb = frame_bytes(100 + i, bones=59, avatar=1, name="B")
            a.sendto(fa[:1024], addr)
            b.sendto(fb[:1024], addr)
            a.sendto(fa[1024:], addr)
            b.sendto(fb[1024:], addr)
            await asyncio.sleep(0.001)
        await sink.wait_frames(20)
    await stop(task)
    by_avatar = {0: [], 1: []}  # type: dict[int, list[int]]
    for p in sink.frames:
        by_avatar[p.frame.avatar].append(p.frame.frame_index)
    assert by_avatar == {0: list(range(10)), 1: list(range(100, 110))}
    assert sink.discarded == []
    assert source.statistics()["senders"] == 2


async def test_garbage_and_oversize_datagrams_cost_only_their_bytes() -> None:
    sink = RecordingSink()
    source, task, addr = await started_udp("udp://127.0.0.1:0?format=binary", sink)
    big = bytes(range(1, 251)) * 240  # 60,000 bytes of noise in one datagram
    with udp_sender() as s:
        s.sendto(frame_bytes(0), addr)
        s.sendto(GARBAGE, addr)
        s.sendto(frame_bytes(1), addr)
        s.sendto(big, addr)
        s.sendto(frame_bytes(2), addr)
        # several frames in one datagram are all taken
        s.sendto(frame_bytes(3) + frame_bytes(4) + frame_bytes(5), addr)
        await sink.wait_frames(6)
        await sink.wait_for(lambda: sum(c for c, _ in sink.discarded) >= len(GARBAGE) + len(big))
    await stop(task)
    assert sink.indices == [0, 1, 2, 3, 4, 5]
    assert sum(c for c, _ in sink.discarded) == len(GARBAGE) + len(big)
    assert source.statistics()["discarded_bytes_total"] == len(GARBAGE) + len(big)


async def test_too_many_senders_forgets_the_quietest() -> None:
    sink = RecordingSink()
    source, task, addr = await started_udp("udp://127.0.0.1:0?senders=2", sink)
    socks = [udp_sender() for _ in range(3)]
    try:
        for k, s in enumerate(socks):
            s.sendto(frame_bytes(k), addr)
        await sink.wait_frames(3)
    finally:
        for s in socks:
            s.close()
    await stop(task)
    stats = source.statistics()
    assert stats["senders"] == 2 and stats["senders_seen"] == 3 and stats["senders_evicted"] == 1


async def test_port_in_use_retries_until_free() -> None:
    holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    holder.bind(("127.0.0.1", 0))
    port = holder.getsockname()[1]
    sink = RecordingSink()
    source = source_from_url(f"udp://127.0.0.1:{port}?format=binary")
    assert isinstance(source, UdpSource)
    task = await run_source(source, sink)
    await sink.wait_for(lambda: len(sink.states) >= 1)
    assert sink.states[0][0] == "reconnecting" and "cannot bind" in sink.states[0][1]
    holder.close()
    await wait_until(lambda: source.bound is not None)
    with udp_sender() as s:
        s.sendto(frame_bytes(7), ("127.0.0.1", port))
        await sink.wait_frames(1)
    await stop(task)
    assert sink.indices == [7]


async def test_a_burst_larger_than_one_wake_reads_arrives_whole_and_in_order() -> None:
    sink = RecordingSink()
    source, task, addr = await started_udp("udp://127.0.0.1:0?format=binary", sink)
    with udp_sender() as s:
        for i in range(100):  # queued together, more than one wake reads: none lost or reordered
            s.sendto(frame_bytes(i), addr)
        await sink.wait_frames(100)
    await stop(task)
    assert sink.indices == list(range(100))
    assert source.datagrams == 100
