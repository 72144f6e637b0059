"""A relay in the test's own event loop: an in-test source, the hub, the publishers."""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field

import numpy as np
from websockets.asyncio.client import ClientConnection
from websockets.exceptions import ConnectionClosed

from relay.hub import Hub
from relay.model import Frame
from relay.protocol.binary import encode_frame
from relay.protocol.text import encode_text
from relay.publish.tcp import TcpPublisher
from relay.publish.websocket import WebSocketPublisher
from relay.ring import Ring
from relay.security import AccessPolicy
from relay.sources.base import IngestSink, Source, SourceState, Wire
from relay.sources.stream import StreamCounters, StreamFeeder, make_decoder


class ScriptedSource(Source):
    """Publishes random 59-bone frames at ``rate`` and remembers every one it sent, so a
    test computes expected values from the frames its own source published."""

    kind = "test"

    def __init__(
        self,
        rate: float = 120.0,
        bones: int = 59,
        avatars: int = 1,
        wire: Wire = "binary",
        burst: int = 1,
    ) -> None:
        """``burst`` > 1: every ``burst`` frame intervals, that many frames of each avatar
        in one chunk through a real :class:`StreamFeeder`, as a byte-stream source reads
        them when the relay is behind (its hub then writes them together)."""
        super().__init__("test://")
        self.burst = burst
        self.wire: Wire = wire
        self.rate = rate
        self.bones = bones
        self.avatars = avatars
        self.sent: dict[tuple[int, int], tuple[Frame, bytes]] = {}
        """(avatar, frame index) -> (frame, raw bytes)."""
        self.running = asyncio.Event()
        self.running.set()
        self.index = 0
        self._rng = np.random.default_rng(7)

    def make(self, index: int, avatar: int) -> tuple[Frame, bytes]:
        data = self._rng.normal(size=(self.bones, 16)).astype(np.float32)
        q = data[:, 6:10]
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        frame = Frame(
            avatar=avatar,
            name=f"Avatar{avatar:02d}",
            frame_index=index + 1,
            data=data,
            contacts=(float(index % 2), 1.0),
        )
        return frame, encode_frame(frame) if self.wire == "binary" else encode_text(frame)

    async def run(self, sink: IngestSink) -> None:
        loop = asyncio.get_running_loop()
        start = loop.time()
        k = 0
        feeder = StreamFeeder(sink, make_decoder(self.wire, "auto"), StreamCounters())
        chunk = b""
        while True:
            if not self.running.is_set():
                await self.running.wait()
                start = loop.time() - k / self.rate
            due = start + k / self.rate
            delay = due - loop.time()
            await asyncio.sleep(max(0.0, delay))
            for avatar in range(self.avatars):
                frame, raw = self.make(self.index, avatar)
                self.sent[(avatar, frame.frame_index)] = (frame, raw)
                if self.burst == 1:
                    sink.publish(frame, raw, time.time(), self.wire)
                else:
                    chunk += raw
            self.index += 1
            if chunk and self.index % self.burst == 0:
                feeder.feed(chunk, time.time())
                chunk = b""
            k += 1


async def watchdog(hub: Hub, interval: float = 0.05) -> None:
    while True:
        await asyncio.sleep(interval)
        hub.tick(time.time())


@dataclass
class Relay:
    hub: Hub
    source: ScriptedSource
    ws: WebSocketPublisher
    tcp: list[TcpPublisher] = field(default_factory=list)
    tasks: list[asyncio.Task[None]] = field(default_factory=list)

    def url(self, query: str = "") -> str:
        return f"ws://127.0.0.1:{self.ws.port}/stream" + (f"?{query}" if query else "")

    @property
    def http(self) -> str:
        return f"http://127.0.0.1:{self.ws.port}"


@contextlib.asynccontextmanager
async def running_relay(
    *,
    rate: float = 120.0,
    ring_frames: int = 256,
    stall_after: float = 2.0,
    stale_after: float | None = 0.3,
    avatars: int = 1,
    wire: Wire = "binary",
    burst: int = 1,
    tcp: tuple[str | None, ...] = (),
    tcp_write_limit: int = 256 * 1024,
    tcp_send_buffer: int | None = None,
    policy: AccessPolicy | None = None,
    **ws_options: object,
) -> AsyncIterator[Relay]:
    hub = Hub(
        Ring(max_frames=ring_frames),
        stale_after=stale_after,
        stall_after=stall_after,
        clock=time.time,
    )
    source = ScriptedSource(rate=rate, avatars=avatars, wire=wire, burst=burst)
    hub.attach_source(source)
    ws = WebSocketPublisher(hub, "127.0.0.1", 0, policy=policy, **ws_options)  # type: ignore[arg-type]
    await ws.start()
    relay = Relay(hub, source, ws)
    for options in tcp:
        listener = TcpPublisher(
            hub,
            "127.0.0.1",
            0,
            options=options,
            policy=policy,
            write_limit=tcp_write_limit,
            send_buffer=tcp_send_buffer,
        )
        await listener.start()
        relay.tcp.append(listener)
    relay.tasks.append(asyncio.create_task(source.run(hub), name="test-source"))
    relay.tasks.append(asyncio.create_task(watchdog(hub), name="test-watchdog"))
    try:
        yield relay
    finally:
        for task in relay.tasks:
            task.cancel()
        for task in relay.tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        hub.set_source_state(SourceState.ENDED, "test over")
        for listener in relay.tcp:
            await listener.close()
        await ws.close()


async def until(predicate: Callable[[], bool], limit: float = 15.0) -> None:
    """Wait (polling) until ``predicate()`` holds, at most ``limit`` seconds."""
    async with asyncio.timeout(limit):
        while not predicate():  # noqa: ASYNC110 - hub counters have no event to wait on
            await asyncio.sleep(0.01)


async def closed_by_peer(ws: ClientConnection, limit: float = 10.0) -> ConnectionClosed:
    """Read until the connection closes; the ConnectionClosed it ended with."""
    try:
        async with asyncio.timeout(limit):
            while True:
                await ws.recv()
    except ConnectionClosed as exc:
        return exc


async def http_get(
    url: str, headers: dict[str, str] | None = None
) -> tuple[int, dict[str, str], bytes]:
    """A plain HTTP/1.1 GET over a real socket."""
    rest = url.split("://", 1)[1]
    hostport, _, path = rest.partition("/")
    host, _, port = hostport.rpartition(":")
    reader, writer = await asyncio.open_connection(host, int(port))
    lines = [f"GET /{path} HTTP/1.1", f"Host: {hostport}"]
    lines += [f"{k}: {v}" for k, v in (headers or {}).items()]
    writer.write(("\r\n".join(lines) + "\r\n\r\n").encode())
    await writer.drain()
    data = await asyncio.wait_for(reader.read(), 10)
    writer.close()
    head, _, body = data.partition(b"\r\n\r\n")
    status_line, *header_lines = head.decode("latin-1").split("\r\n")
    status = int(status_line.split()[1])
    got = {}
    for line in header_lines:
        k, _, v = line.partition(":")
        got[k.strip().lower()] = v.strip()
    return status, got, body
