"""What reading a peer's bytes allocates: the relay's sockets read into one buffer.

asyncio reads a plain protocol's socket with ``recv(256 KiB)``: a 256 KiB allocation per
read, which on glibc either costs ``mmap``/``mremap``/``munmap`` each time or, once the
allocator's mmap threshold has risen, leaves the heap growing with fragments (at 1,000
subscribers, +7 MB of free heap in 270 s while the bytes in use stayed flat). The UDP
source's datagram transport did the same with ``recvfrom``. Each test here makes a peer
send many small messages, one read each, to a real relay socket and
checks, with ``tracemalloc``, that no read left a transient allocation anywhere near
that size, and that every message still did what it should. The clients read with small
buffers of their own (``sock_recv(4096)``), so their reads cannot hide the relay's.
"""

from __future__ import annotations

import asyncio
import base64
import os
import socket
import tracemalloc
from collections.abc import Awaitable, Callable

from relay.sources.factory import source_from_url
from relay.sources.tcp import TcpSource
from tests.publish.helpers import running_relay, until
from tests.sources.standins import (
    AxisNeuronStandIn,
    RecordingSink,
    frame_bytes,
    run_source,
    started_udp,
    stop,
    stream_frames,
    udp_sender,
)

TRANSIENT_LIMIT = 64 * 1024
"""Well above what one small message costs the relay, well below asyncio's 256 KiB."""


async def transient_peak(work: Callable[[], Awaitable[None]]) -> int:
    """Bytes allocated at the worst moment of ``work`` beyond what it leaves allocated."""
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        await work()
        current, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return peak - current


async def raw_connect(port: int) -> socket.socket:
    loop = asyncio.get_running_loop()
    sock = socket.socket()
    sock.setblocking(False)
    await loop.sock_connect(sock, ("127.0.0.1", port))
    return sock


async def recv_until(sock: socket.socket, marker: bytes, limit: float = 5.0) -> bytes:
    loop = asyncio.get_running_loop()
    data = b""
    async with asyncio.timeout(limit):
        while marker not in data:
            chunk = await loop.sock_recv(sock, 4096)
            if not chunk:
                raise ConnectionError(f"closed before {marker!r}: {data[-200:]!r}")
            data += chunk
    return data


def masked_ping(payload: bytes) -> bytes:
    """A client's WebSocket ping frame (RFC 6455: client frames are masked)."""
    mask = os.urandom(4)
    body = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
    return bytes([0x89, 0x80 | len(payload)]) + mask + body


async def spaced() -> None:
    """A pause long enough that the relay reads each message on its own."""
    await asyncio.sleep(0.01)


async def test_websocket_pings_are_read_without_a_buffer_per_read() -> None:
    loop = asyncio.get_running_loop()
    async with running_relay(rate=20.0) as relay:
        sock = await raw_connect(relay.ws.port)
        key = base64.b64encode(os.urandom(16)).decode()
        request = (
            "GET /stream?format=binary&rate=1 HTTP/1.1\r\n"
            f"Host: 127.0.0.1:{relay.ws.port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
        )
        await loop.sock_sendall(sock, request.encode())
        assert b" 101 " in await recv_until(sock, b"\r\n\r\n")
        payloads = [f"p{i:03d}".encode() for i in range(40)]

        async def pings() -> None:
            for p in payloads:
                await loop.sock_sendall(sock, masked_ping(p))
                await spaced()

        excess = await transient_peak(pings)
        # every ping was read and answered: the last pong carries the last payload
        replies = await recv_until(sock, b"\x8a\x04" + payloads[-1])
        sock.close()
    for p in payloads:
        assert b"\x8a\x04" + p in replies  # pong, unmasked, 4 bytes, the ping's payload
    assert excess < TRANSIENT_LIMIT, f"{excess} bytes at once for 40 pings"


async def test_tcp_subscriber_lines_are_read_without_a_buffer_per_read() -> None:
    loop = asyncio.get_running_loop()
    async with running_relay(rate=20.0, tcp=(None,)) as relay:
        sock = await raw_connect(relay.tcp[0].port)

        async def hello_and_chatter() -> None:
            # the options line arrives a few bytes at a time, then lines the relay ignores
            for piece in (b"format=json&", b"bones=Hips&", b"rate=20\n"):
                await loop.sock_sendall(sock, piece)
                await spaced()
            for i in range(30):
                await loop.sock_sendall(sock, b"noise %d\n" % i)
                await spaced()

        excess = await transient_peak(hello_and_chatter)
        data = await recv_until(sock, b'"type":"frame"')
        sock.close()
    assert b'"type":"hello"' in data and b'"Hips"' in data
    assert excess < TRANSIENT_LIMIT, f"{excess} bytes at once for 33 small reads"


async def test_tcp_source_frames_are_read_without_a_buffer_per_read() -> None:
    async with AxisNeuronStandIn(stream_frames(rate=100, count=30)) as server:
        source = source_from_url(server.url + "?format=binary")
        assert isinstance(source, TcpSource)
        sink = RecordingSink()

        async def frames() -> None:
            task = await run_source(source, sink)
            await sink.wait_frames(30)
            await stop(task)

        excess = await transient_peak(frames)
    assert sink.indices == list(range(30))
    assert [p.raw for p in sink.frames] == [frame_bytes(i) for i in range(30)]
    assert excess < TRANSIENT_LIMIT, f"{excess} bytes at once for 30 frames"


async def test_many_subscribers_reading_at_once_get_their_own_bytes() -> None:
    """One buffer serves every connection: interleaved reads must not mix their bytes."""
    loop = asyncio.get_running_loop()
    async with running_relay(rate=20.0, tcp=(None,)) as relay:
        socks = [await raw_connect(relay.tcp[0].port) for _ in range(20)]
        bones = ["Hips", "Head", "LeftHand", "RightHand", "Spine"]
        for i, sock in enumerate(socks):  # each line in two pieces, all interleaved
            await loop.sock_sendall(sock, f"format=json&bones={bones[i % 5]}".encode())
        await asyncio.sleep(0.02)
        for sock in socks:
            await loop.sock_sendall(sock, b"&rate=20\n")
        replies = [await recv_until(sock, b'"type":"frame"') for sock in socks]
        await until(lambda: len(relay.hub.subscribers()) == 20)
        for sock in socks:
            sock.close()
    for i, data in enumerate(replies):
        hello = data.split(b"\n", 1)[0]
        assert b'"type":"hello"' in hello
        assert f'"bones":["{bones[i % 5]}"]'.encode() in hello, hello


async def test_udp_source_datagrams_are_read_without_a_buffer_per_read() -> None:
    sink = RecordingSink()
    _, task, addr = await started_udp("udp://127.0.0.1:0?format=binary", sink)
    with udp_sender() as out:

        async def datagrams() -> None:
            for i in range(30):
                out.sendto(frame_bytes(i), addr)
                await spaced()
            await sink.wait_frames(30)

        excess = await transient_peak(datagrams)
    await stop(task)
    assert sink.indices == list(range(30))
    assert [p.raw for p in sink.frames] == [frame_bytes(i) for i in range(30)]
    assert excess < TRANSIENT_LIMIT, f"{excess} bytes at once for 30 datagrams"
