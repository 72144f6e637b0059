"""A connection's objects are freed as it ends, whatever the peer did.

A reference cycle among a connection's objects leaves them all (the connection, its
transport, socket object, tasks and buffers) to a full garbage collection, and a full
collection holds the event loop for as long as it takes to traverse every object: a
flood of refused handshakes then stalled the stream for tens of milliseconds at a time,
and honest subscribers lost the frames superseded meanwhile. Here a relay runs in the
test's own process, peers on raw sockets (no client library of ours in the way) end in
every way a peer can, and the collector, told to keep what it finds, must find nothing
of the relay's side.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import socket
import types
from collections import deque
from collections.abc import AsyncIterator, Awaitable, Callable

import pytest
import pytest_asyncio

from relay.server import Relay, ServeSettings, TcpListen
from tests.e2e.attackers import (
    handshake,
    masked,
    raw_connect,
    read_some,
    rst_close,
    subscribe_raw,
)

pytestmark = [pytest.mark.timeout(60), pytest.mark.asyncio(loop_scope="module")]

SIM = "sim://?bones=21&rate=120&motion=idle"
SERVER_SIDE = ("relay.", "websockets.", "asyncio.selector_events", "asyncio.trsock")
"""Modules whose objects in the garbage are the relay's side of a connection (the
peers here use plain sockets and the event loop's ``sock_*`` calls)."""


@pytest_asyncio.fixture(loop_scope="module", scope="module")
async def relay() -> AsyncIterator[Relay]:
    settings = ServeSettings(
        source=SIM,
        ws_port=0,
        tcp=(TcpListen("127.0.0.1", 0),),
        grace_period=2.0,
        max_variants=2,
        foxglove=("127.0.0.1", 0),
    )
    async with Relay(settings, handle_signals=False) as relay:
        yield relay


def name(o: object) -> str:
    t = type(o)
    if isinstance(o, types.MethodType):
        return f"method {o.__func__.__qualname__}"
    if isinstance(o, types.FrameType):
        return f"frame of {o.f_code.co_qualname}"
    return f"{t.__module__}.{t.__qualname__}"


def cycle_of(root: object, garbage: list[object]) -> str:
    """The shortest way from ``root`` back to itself through ``garbage`` (to say which
    reference makes the cycle)."""
    among = {id(o) for o in garbage}
    came: dict[int, tuple[object, int | None]] = {id(root): (root, None)}
    queue = deque([root])
    while queue:
        o = queue.popleft()
        for r in gc.get_referents(o):
            if r is root:
                path, k = [name(o)], came[id(o)][1]
                while k is not None:
                    path.append(name(came[k][0]))
                    k = came[k][1]
                return " -> ".join([name(root), *reversed(path[:-1]), name(root)])
            if id(r) in among and id(r) not in came:
                came[id(r)] = (r, id(o))
                queue.append(r)
    return f"{name(root)} (held by a cycle elsewhere)"


def relay_garbage() -> list[str]:
    """Collect, keeping what the collector finds: the cycles of the relay's side."""
    gc.set_debug(gc.DEBUG_SAVEALL)
    try:
        gc.collect()
        garbage = list(gc.garbage)
    finally:
        gc.set_debug(0)
        gc.garbage.clear()
    ours = [o for o in garbage if type(o).__module__.startswith(SERVER_SIDE)]
    return sorted({cycle_of(o, garbage) for o in ours[:20]})


async def settled(relay: Relay) -> None:
    """Until the relay holds no connection (at most 5 s)."""
    for _ in range(500):
        access = relay.ws.policy.statistics()
        if access["connections"] == 0 and access["pending"] == 0:
            await asyncio.sleep(0.05)  # the handler tasks' last steps
            return
        await asyncio.sleep(0.01)
    raise AssertionError(f"connections still held: {access}")


KEPT = "coords=unity&bones=body"
"""The contract a subscriber holds through each test (the peers share its variant)."""


async def subscribed_then(port: int, leave: str, query: str = KEPT) -> None:
    head, sock = await subscribe_raw(port, query)
    assert head.startswith(b"HTTP/1.1 101"), head[:80]
    await read_some(sock)  # the hello, a frame or two
    if leave == "close-frame":
        await asyncio.get_running_loop().sock_sendall(sock, masked(0x8, b"\x03\xe8"))
        await read_some(sock)  # the relay's close frame
        sock.close()
    elif leave == "rst":
        rst_close(sock)
    else:
        sock.close()


async def refused(port: int, path: str, expect: bytes) -> None:
    sock = await raw_connect(port)
    await asyncio.get_running_loop().sock_sendall(sock, handshake(path))
    answer = await read_some(sock)
    assert answer.startswith(expect), answer[:120]
    sock.close()


async def vanished(port: int, sent: bytes, leave: str) -> None:
    sock = await raw_connect(port)
    if sent:
        await asyncio.get_running_loop().sock_sendall(sock, sent)
        await asyncio.sleep(0.05)
    if leave == "rst":
        rst_close(sock)
    else:
        sock.close()


async def tcp_subscriber(port: int, line: bytes, leave: str) -> None:
    loop = asyncio.get_running_loop()
    sock = await raw_connect(port)
    await loop.sock_sendall(sock, line)
    await read_some(sock)
    if leave == "rst":
        rst_close(sock)
    else:
        sock.close()


async def foxglove_client(relay: Relay, leave: str) -> None:
    """A Foxglove client: the handshake with its subprotocol, the server's serverInfo
    and advertise read, then gone."""
    foxglove = relay._built().foxglove
    assert foxglove is not None
    sock = await raw_connect(foxglove.port)
    extra = "Sec-WebSocket-Protocol: foxglove.websocket.v1\r\n"
    await asyncio.get_running_loop().sock_sendall(sock, handshake("/", extra=extra))
    answer = await read_some(sock)
    assert answer.startswith(b"HTTP/1.1 101"), answer[:120]
    if leave == "rst":
        rst_close(sock)
    else:
        sock.close()


Peer = Callable[[Relay], Awaitable[None]]
PEERS: dict[str, Peer] = {
    "ws subscriber, close frame": lambda r: subscribed_then(r.ws.port, "close-frame"),
    "ws subscriber, FIN": lambda r: subscribed_then(r.ws.port, "fin"),
    "ws subscriber, RST": lambda r: subscribed_then(r.ws.port, "rst"),
    "ws preroll, RST": lambda r: subscribed_then(r.ws.port, "rst", KEPT + "&preroll=200"),
    "ws refused 503 (variants)": lambda r: refused(
        r.ws.port, "/stream?coords=ros&heading=10&bones=body", b"HTTP/1.1 503"
    ),
    "ws refused 400 (options)": lambda r: refused(
        r.ws.port, "/stream?format=nope", b"HTTP/1.1 400"
    ),
    "unknown route 404": lambda r: refused(r.ws.port, "/nowhere", b"HTTP/1.1 404"),
    "request, RST": lambda r: vanished(r.ws.port, handshake(), "rst"),
    "half a request, FIN": lambda r: vanished(r.ws.port, handshake()[:40], "fin"),
    "request and garbage": lambda r: vanished(r.ws.port, handshake() + bytes(range(256)), "fin"),
    "tcp subscriber, FIN": lambda r: tcp_subscriber(r.tcp[0].port, b"format=json\n", "fin"),
    "tcp subscriber, RST": lambda r: tcp_subscriber(r.tcp[0].port, b"format=json\n", "rst"),
    "tcp bad options": lambda r: tcp_subscriber(r.tcp[0].port, b"format=nope\n", "fin"),
    "foxglove client, FIN": lambda r: foxglove_client(r, "fin"),
    "foxglove client, RST": lambda r: foxglove_client(r, "rst"),
}


@pytest.mark.parametrize("peer", list(PEERS))
async def test_a_connection_that_ends_leaves_no_cycle_for_the_collector(
    relay: Relay, peer: str
) -> None:
    # one variant held by a subscriber the whole time: with max_variants=2 and the
    # peers' own, a third contract is refused
    head, keeper = await subscribe_raw(relay.ws.port, KEPT)
    assert head.startswith(b"HTTP/1.1 101")
    drain = asyncio.create_task(_drain(keeper))
    try:
        _, other = await subscribe_raw(relay.ws.port, "coords=ros&bones=body")
        others = asyncio.create_task(_drain(other))
        await asyncio.sleep(0.2)
        gc.collect()  # what came before this test is not its business
        gc.disable()  # nor may a collection free the peers' objects before we look
        for _ in range(3):
            await PEERS[peer](relay)
        await asyncio.sleep(0.3)
        assert relay.ws.policy.statistics()["connections"] == 2  # the peers' slots are back
        cycles = relay_garbage()
        assert not cycles, "cycles left for the collector:\n" + "\n".join(cycles)
    finally:
        gc.enable()
        for sock in (keeper, other):
            with contextlib.suppress(OSError):
                sock.close()
        for task in (drain, others):
            task.cancel()
        await settled(relay)


async def _drain(sock: socket.socket) -> None:
    loop = asyncio.get_running_loop()
    with contextlib.suppress(OSError):
        while await loop.sock_recv(sock, 1 << 20):
            pass
