"""Serial sources: a pseudo-terminal pair and pyserial's socket:// against a TCP stand-in."""

from __future__ import annotations

import asyncio
import os
import tty
from pathlib import Path

from relay.sources.base import SourceState
from relay.sources.factory import source_from_url
from relay.sources.serial import SerialSource

from .standins import (
    AxisNeuronStandIn,
    RecordingSink,
    frame_bytes,
    run_source,
    stop,
    stream_frames,
    wait_until,
)

GARBAGE = bytes(range(1, 250)) * 2


class Pty:
    """A pseudo-terminal pair: the test writes to the master, the source opens the slave."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # bytes pass unchanged even before pyserial configures it
        self.path = os.ttyname(self.slave)

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = os.write(self.master, view)
            view = view[n:]

    def close(self) -> None:
        os.close(self.slave)
        os.close(self.master)


async def wait_open(source: SerialSource, openings: int = 1) -> None:
    await wait_until(lambda: source.openings >= openings and source.connection == "connected")


async def test_pty_frames_and_garbage() -> None:
    pty = Pty()
    try:
        source = source_from_url(f"serial://{pty.path}?baud=921600")
        assert isinstance(source, SerialSource)
        assert source.port_url == pty.path and source.baudrate == 921600
        sink = RecordingSink()
        task = await run_source(source, sink)
        await wait_open(source)
        pty.write(frame_bytes(0) + GARBAGE + frame_bytes(1))
        pty.write(frame_bytes(2)[:500])
        await asyncio.sleep(0.05)
        pty.write(frame_bytes(2)[500:] + frame_bytes(3))
        await sink.wait_frames(4)
        await stop(task)
    finally:
        pty.close()
    assert sink.indices == [0, 1, 2, 3]
    assert all(p.raw == frame_bytes(p.frame.frame_index) for p in sink.frames)
    assert sum(c for c, _ in sink.discarded) == len(GARBAGE)
    stats = source.statistics()
    assert stats["kind"] == "serial" and stats["frames"] == 4 and stats["openings"] == 1


async def test_device_disappears_and_comes_back(tmp_path: Path) -> None:
    """The source opens a symlink; the pty behind it closes (device gone), a new one
    appears under the same name: frames resume."""
    link = tmp_path / "ttyNEURON"
    first = Pty()
    link.symlink_to(first.path)
    source = source_from_url(f"serial://{link}?format=binary&backoff=0.05&backoff_max=0.2")
    assert isinstance(source, SerialSource)
    sink = RecordingSink()
    task = await run_source(source, sink)
    second: Pty | None = None
    try:
        await wait_open(source)
        first.write(frame_bytes(0) + frame_bytes(1))
        await sink.wait_frames(2)
        first.close()  # unplugged
        link.unlink()
        await sink.wait_for(lambda: len(sink.states) >= 1)
        assert sink.states[0][0] == SourceState.RECONNECTING
        assert "device lost" in sink.states[0][1]
        await asyncio.sleep(0.3)  # reopening fails meanwhile: no such file
        assert source.open_failures >= 1
        second = Pty()
        link.symlink_to(second.path)
        await wait_open(source, openings=2)
        second.write(frame_bytes(50) + frame_bytes(51))
        await sink.wait_frames(4)
    finally:
        await stop(task)
        if second is not None:
            second.close()
    assert sink.indices == [0, 1, 50, 51]
    assert [s for s, _, _ in sink.states] == [SourceState.RECONNECTING]
    assert source.statistics()["reconnects"] == 1


async def test_missing_device_retries_with_backoff(tmp_path: Path) -> None:
    source = source_from_url(
        f"serial://{tmp_path}/nothing?format=binary&backoff=0.05&backoff_max=0.1"
    )
    assert isinstance(source, SerialSource)
    sink = RecordingSink()
    task = await run_source(source, sink)
    await asyncio.sleep(0.6)
    await stop(task)
    # 0.05, 0.1, 0.1, ... (+-20 %): 5 to 9 attempts in 0.6 s
    assert 4 <= source.open_attempts <= 10, source.open_attempts
    assert [s for s, _, _ in sink.states] == [SourceState.RECONNECTING]
    assert "cannot open" in sink.states[0][1]


async def test_pyserial_socket_url_against_a_tcp_standin() -> None:
    server = await AxisNeuronStandIn(stream_frames(rate=300)).start()
    port = server.port
    source = source_from_url(
        f"socket://127.0.0.1:{port}?format=binary&backoff=0.05&backoff_max=0.2"
    )
    assert isinstance(source, SerialSource)
    assert source.port_url == f"socket://127.0.0.1:{port}"
    sink = RecordingSink()
    task = await run_source(source, sink)
    try:
        await sink.wait_frames(5)
        await server.kill()
        await sink.wait_for(lambda: len(sink.states) >= 1)
        assert sink.states[0][0] == SourceState.RECONNECTING
        n = len(sink.frames)
        server = await AxisNeuronStandIn(stream_frames(rate=300, start=500), port=port).start()
        await sink.wait_for(lambda: len(sink.frames) >= n + 5)
    finally:
        await stop(task)
        await server.kill()
    # pyserial flushes its input when it opens a port, so a stream may lose its first
    # frame to the flush; after that, every frame, in order
    first = sink.indices[0]
    assert first <= 1 and sink.indices[:5] == list(range(first, first + 5))
    again = sink.indices[n]
    assert 500 <= again <= 501 and sink.indices[n : n + 5] == list(range(again, again + 5))
    assert all(p.raw == frame_bytes(p.frame.frame_index) for p in sink.frames)


async def test_serial_plus_socket_is_the_same_source() -> None:
    async with AxisNeuronStandIn(stream_frames(rate=300, count=3)) as server:
        source = source_from_url(f"serial+socket://127.0.0.1:{server.port}?format=binary")
        assert isinstance(source, SerialSource)
        sink = RecordingSink()
        task = await run_source(source, sink)
        await sink.wait_for(lambda: 2 in sink.indices)
        await stop(task)
    assert sink.indices in ([0, 1, 2], [1, 2])  # the first may go to pyserial's flush


async def test_cancel_stops_the_reader_thread_promptly() -> None:
    pty = Pty()
    try:
        source = source_from_url(f"serial://{pty.path}?format=binary")
        assert isinstance(source, SerialSource)
        task = await run_source(source, RecordingSink())
        await wait_open(source)
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        await stop(task)
        assert loop.time() - t0 < 1.0
        import threading

        assert not [t for t in threading.enumerate() if t.name.startswith("serial reader")]
    finally:
        pty.close()
