"""What the source tests share: frames, a recording sink, an Axis Neuron stand-in.

The stand-in is a small asyncio TCP server that writes Calc frames built with
``encode_frame``, the way Axis Neuron's Calc port does (calc-stream.md section 1).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import socket
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from relay.model import Frame, Tokens, empty_frame_data
from relay.protocol.binary import encode_frame
from relay.sources.base import SourceState, Wire
from relay.sources.factory import source_from_url
from relay.sources.udp import UdpSource


def make_frame(index: int, *, bones: int = 21, avatar: int = 0, name: str = "Avatar00") -> Frame:
    """A plausible frame: unit quaternions, finite values that change with ``index``."""
    data = empty_frame_data(bones)
    k = np.arange(bones, dtype=np.float32)
    angle = 0.01 * index + 0.05 * k
    data[:, 0] = 0.1 * k
    data[:, 1] = 0.9 + 0.001 * index
    data[:, 2] = -0.02 * k
    data[:, 3:6] = 0.01
    data[:, 6] = np.cos(angle / 2)
    data[:, 9] = np.sin(angle / 2)
    data[:, 10:13] = (0.0, 0.0, 1.0)
    data[:, 13:16] = 0.001 * index
    return Frame(
        avatar=avatar,
        name=name,
        frame_index=index,
        data=data,
        contacts=(1.0, 0.0),
        version=(1, 0, 0, 0),
        tokens=Tokens.CALC,
    )


def frame_bytes(index: int, **kw: object) -> bytes:
    return encode_frame(make_frame(index, **kw))  # type: ignore[arg-type]


@dataclass
class Published:
    frame: Frame
    raw: bytes
    t: float
    wire: Wire


@dataclass
class RecordingSink:
    """An IngestSink that remembers every call, and lets a test wait for them."""

    frames: list[Published] = field(default_factory=list)
    states: list[tuple[SourceState, str, float]] = field(default_factory=list)
    discarded: list[tuple[int, str]] = field(default_factory=list)
    _changed: asyncio.Event = field(default_factory=asyncio.Event)

    def publish(
        self, frame: Frame, raw: bytes, t: float, wire: Wire, seq: int | None = None
    ) -> None:
        assert seq is None
        self.frames.append(Published(frame, raw, t, wire))
        self._changed.set()

    def set_source_state(self, state: SourceState, detail: str = "") -> None:
        self.states.append((state, detail, time.monotonic()))
        self._changed.set()

    def bytes_discarded(self, count: int, reason: str) -> None:
        self.discarded.append((count, reason))
        self._changed.set()

    @property
    def indices(self) -> list[int]:
        return [p.frame.frame_index for p in self.frames]

    async def wait_for(self, cond: Callable[[], bool], within: float = 5.0) -> None:
        """Until ``cond()`` holds; fails the test after ``within`` seconds."""
        async with asyncio.timeout(within):
            while not cond():
                self._changed.clear()
                await self._changed.wait()

    async def wait_frames(self, n: int, within: float = 5.0) -> None:
        await self.wait_for(lambda: len(self.frames) >= n, within)


Script = Callable[[asyncio.StreamReader, asyncio.StreamWriter, int], Awaitable[None]]
"""What the stand-in does with connection number ``n`` (0-based)."""


class AxisNeuronStandIn:
    """A TCP server on 127.0.0.1 that runs ``script`` for each connection."""

    def __init__(self, script: Script, port: int = 0) -> None:
        self.script = script
        self.port = port
        self.accepts: list[float] = []
        self.server: asyncio.Server | None = None
        self.writers: list[asyncio.StreamWriter] = []
        self.tasks: set[asyncio.Task[None]] = set()

    async def start(self) -> AxisNeuronStandIn:
        self.server = await asyncio.start_server(self._handle, "127.0.0.1", self.port)
        self.port = self.server.sockets[0].getsockname()[1]
        return self

    @property
    def url(self) -> str:
        return f"tcp://127.0.0.1:{self.port}"

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        n = len(self.accepts)
        self.accepts.append(time.monotonic())
        self.writers.append(writer)
        task = asyncio.current_task()
        assert task is not None
        self.tasks.add(task)  # type: ignore[arg-type]
        try:
            await self.script(reader, writer, n)
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            writer.close()
            self.tasks.discard(task)  # type: ignore[arg-type]

    async def kill(self) -> None:
        """Stop listening and drop every connection at once (abort, like a crash)."""
        assert self.server is not None
        self.server.close()
        for w in self.writers:
            w.transport.abort()
        for t in list(self.tasks):
            t.cancel()
        await self.server.wait_closed()
        self.writers.clear()

    async def __aenter__(self) -> AxisNeuronStandIn:
        return await self.start()

    async def __aexit__(self, *exc: object) -> None:
        await self.kill()


def stream_frames(
    rate: float = 200.0, count: int | None = None, start: int = 0, **kw: object
) -> Script:
    """A script that writes frames at ``rate`` Hz, paced by absolute time."""

    async def script(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, n: int) -> None:
        t0 = time.monotonic()
        i = 0
        while count is None or i < count:
            writer.write(frame_bytes(start + i, **kw))
            await writer.drain()
            i += 1
            delay = t0 + i / rate - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
        await asyncio.sleep(3600)

    return script


def send_then_hold(chunks: Sequence[bytes], hold: float = 3600.0) -> Script:
    async def script(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, n: int) -> None:
        for c in chunks:
            writer.write(c)
            await writer.drain()
        await asyncio.sleep(hold)

    return script


async def run_source(source: object, sink: RecordingSink) -> asyncio.Task[None]:
    """Start ``source.run(sink)`` as a task (the test cancels it)."""
    task = asyncio.create_task(source.run(sink), name="source under test")  # type: ignore[attr-defined]
    await asyncio.sleep(0)
    return task


async def started_udp(
    url: str, sink: RecordingSink
) -> tuple[UdpSource, asyncio.Task[None], tuple[str, int]]:
    """A ``udp://`` source from ``url`` running into ``sink``, once it is bound."""
    source = source_from_url(url)
    assert isinstance(source, UdpSource)
    task = await run_source(source, sink)
    await wait_until(lambda: source.bound is not None)
    assert source.bound is not None
    return source, task, source.bound


def udp_sender() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


async def stop(task: asyncio.Task[None]) -> None:
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await asyncio.wait_for(task, 3.0)


async def wait_until(cond: Callable[[], bool], within: float = 5.0) -> None:
    """Poll ``cond()`` (for state kept by a source, which has no event to wait on)."""
    async with asyncio.timeout(within):
        while not cond():  # noqa: ASYNC110
            await asyncio.sleep(0.01)


def spacing(times: Sequence[float]) -> list[float]:
    return [b - a for a, b in itertools.pairwise(times)]


def close_to(a: float, b: float, rel: float) -> bool:
    return math.isclose(a, b, rel_tol=rel)
