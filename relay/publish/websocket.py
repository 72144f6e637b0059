"""WebSocket publishing and the HTTP routes on the same port (subscriber-api.md 2 and 4).

``ws://HOST:PORT/stream?OPTIONS``. Every connection takes a slot among those that have
not subscribed yet as soon as it is accepted (``AccessPolicy.hold``) and gives back
whatever slot it holds in ``connection_lost``, the one path every connection takes out,
however the peer leaves (FIN, RST, garbage, mid-handshake). The handshake is where a
client is refused, before any data flows: ``process_request`` checks the Host (403 on
every route), then for ``/stream`` parses the options (HTTP 400 naming the bad option),
checks the Origin and the token (``token`` option or ``Authorization: Bearer``), asks the
hub for room for a new variant (503 naming ``max_variants``) and turns the hold into a
subscribed connection's slot (503 at the connection limits). Other paths are the HTTP
routes of :mod:`relay.publish.http`.

What one client can make the relay hold is bounded: while its transport is over its
write bound, its socket is not read (so pings it sends cannot queue pongs without
bound, and application pings get no pong), and a close that cannot complete because
the peer reads nothing ends in an abort after ``close_grace`` seconds.

Frames do not go through ``Connection.send()``. The hub writes one prebuilt WebSocket
frame (``framing.websocket_frame``: unmasked, unfragmented, uncompressed) straight to each
connection's transport. This module is the one place that does it, in
:class:`WebSocketSink`, and it keeps the connection's state consistent:

- compression is off for the whole server (``compression=None``), so no extension can
  be negotiated and every connection expects the same bytes;
- bytes are written only while the protocol is OPEN, the transport is not closing and
  no fragmented ``send()`` is in progress (this module never starts one), so a frame can
  never land in the middle of another message;
- websockets itself writes only whole frames, synchronously (pongs, pings, the close
  frame), so frames written here interleave with its own at frame boundaries.

Per connection there are only waiting tasks, under one TaskGroup: reading client
messages (``{"type":"ping"}`` -> pong), catching up a ``sequential`` subscriber from the
ring when its transport drains, and closing when the hub asks (stall watchdog: 1013).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import ssl as ssl_module
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import orjson
from websockets.asyncio.server import Server, ServerConnection
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response
from websockets.protocol import OPEN

from relay import messages
from relay.errors import Refusal, SubscriptionError
from relay.framing import WEBSOCKET, Framing, websocket_frame
from relay.hub import Hub, Subscriber
from relay.jsonbound import loads_bounded
from relay.publish.http import (
    DEFAULT_STATIC,
    AccessCollector,
    HttpRoutes,
    bearer,
    response,
    single_header,
)
from relay.publish.sinks import TransportSink
from relay.publish.tcp import set_send_buffer
from relay.publish.wsconn import (
    CLOSE_GRACE,
    RelayConnection,
    RelayServer,
    close_as_asked,
    peer_name,
)
from relay.security import AccessPolicy

logger = logging.getLogger(__name__)

DEFAULT_WRITE_LIMIT = 256 * 1024
"""Bytes a connection's transport may hold before it misses frames (~25 json frames)."""


class WebSocketSink(TransportSink):
    """The hub's view of one WebSocket connection: direct writes of prebuilt frames."""

    framing: Framing = WEBSOCKET
    __slots__ = (
        "_conn",
        "_protocol",
        "_transport",
        "catch_up_wanted",
        "close_request",
        "ended",
        "ok",
    )

    def __init__(self, conn: ServerConnection, peer: str) -> None:
        self._conn = conn
        self._protocol = conn.protocol
        self._transport = conn.transport
        self.peer = peer
        self.catch_up_wanted = asyncio.Event()
        self.ended = asyncio.Event()
        self.close_request: tuple[int, str] | None = None
        self.ok = False
        """Open, no fragmented send in progress, transport buffer under its bound: kept
        current by :class:`RelayConnection` (the server's ``write_limit`` is the bound:
        the transport pauses the connection as soon as its buffer goes above it, and
        resumes it below a quarter)."""
        self._attach(self._transport)
        if isinstance(conn, RelayConnection):
            conn.relay_sink = self
            conn.refresh()
        else:  # pragma: no cover - the publisher always builds RelayConnection
            self.ok = conn.protocol.state is OPEN

    def can_write(self) -> bool:
        """May a prebuilt frame be written now (see ``ok``)? ``is_closing`` covers a
        transport that failed a send and has not told the connection yet."""
        return self.ok and not self._closing()

    def write(self, data: bytes) -> None:
        """Write one whole, prebuilt frame (dropped if the connection is not open)."""
        self._not_direct()
        if (
            self._protocol.state is OPEN
            and self._conn.send_in_progress is None
            and not self._closing()
        ):
            self._transport.write(data)

    def is_gone(self) -> bool:
        """The connection is closing or closed (not merely slow)."""
        return self._protocol.state is not OPEN or self._closing()

    def close(self, code: int, reason: str) -> None:
        """Asked by the hub (stall watchdog, shutdown): the connection's task closes it;
        if the close cannot complete (the peer reads nothing), the transport is aborted
        after ``CLOSE_GRACE`` seconds, so the hub's word is final."""
        if self.close_request is None:
            self.close_request = (code, reason)
            if isinstance(self._conn, RelayConnection):
                self._conn.abort_after(CLOSE_GRACE)
        self.ended.set()

    def request_catch_up(self) -> None:
        self.catch_up_wanted.set()

    def detach(self) -> None:
        """The connection has ended: write nowhere from now on, and hold no reference to
        itself (its direct path held ``can_write``), so it is freed as it ends."""
        self._detached()

    def control(self, message: dict[str, object]) -> None:
        """A JSON text message (hello, pong) through the same direct path."""
        self.write(websocket_frame(orjson.dumps(message), text=True))

    def reply(self, message: dict[str, object]) -> bool:
        """An answer to the client (a pong): written only while the transport is under
        its bound, so a client that asks and never reads cannot grow the relay's memory;
        False when it was not written."""
        if not self.can_write():
            return False
        self.control(message)
        return True


class WebSocketPublisher(RelayServer):
    """Serves ``/stream`` subscribers and the HTTP routes on one port."""

    def __init__(
        self,
        hub: Hub,
        host: str = "127.0.0.1",
        port: int = 7300,
        *,
        policy: AccessPolicy | None = None,
        ssl: ssl_module.SSLContext | None = None,
        static_dir: Path | None = DEFAULT_STATIC,
        write_limit: int = DEFAULT_WRITE_LIMIT,
        ping_interval: float | None = 20.0,
        close_timeout: float = 2.0,
        status_extra: Callable[[], dict[str, object]] | None = None,
        clock: Callable[[], float] = time.time,
        send_buffer: int | None = None,
    ) -> None:
        """``write_limit``: bytes a connection's transport may hold before it misses
        frames; ``send_buffer``: SO_SNDBUF per connection (None: kernel autotuning)."""
        self.hub = hub
        self.host = host
        self.port = port
        self.policy = policy or AccessPolicy()
        self.ssl = ssl
        self.write_limit = write_limit
        self.send_buffer = send_buffer
        self.ping_interval = ping_interval
        self.close_timeout = close_timeout
        self.clock = clock
        self.routes = HttpRoutes(
            hub,
            static_dir=static_dir,
            status_extra=status_extra,
            check_token=self.policy.check_token,
        )
        self.routes.registry.register(AccessCollector(self.policy.statistics))
        self._server: Server | None = None
        self._connections: set[RelayConnection] = set()
        """Every accepted connection until it is lost (handshake or not)."""
        self.connections = 0
        """Subscribers streaming now."""
        self.refused = 0
        self.pongs_dropped = 0
        """Application pings not answered because the client was not reading."""

    @property
    def url(self) -> str:
        scheme = "wss" if self.ssl else "ws"
        return f"{scheme}://{self._netloc()}/stream"

    @property
    def http_url(self) -> str:
        scheme = "https" if self.ssl else "http"
        return f"{scheme}://{self._netloc()}/"

    async def start(self) -> None:
        """Bind and start accepting; ``port`` is the real one afterwards (port 0)."""
        await self._bind(self._handler, self._process_request, name="_Connection")
        logger.info("WebSocket and HTTP on %s (dashboard %s)", self.url, self.http_url)

    # -- accepting and the handshake -----------------------------------------------------

    def _process_request(self, conn: ServerConnection, request: Request) -> Response | None:
        assert isinstance(conn, RelayConnection)
        try:
            return self._admit(conn, request)
        except (SubscriptionError, Refusal) as exc:
            return self._refusal(conn, exc, ("WebSocket subscriber", "request"))

    def _admit(self, conn: RelayConnection, request: Request) -> Response | None:
        """The checks of one request, in order; None lets a ``/stream`` handshake go on
        (the connection then holds a subscriber's slot and a variant reservation)."""
        conn.check_refused()
        headers = request.headers
        host = single_header(headers, "Host")
        self.policy.check_host(host)
        token = bearer(single_header(headers, "Authorization"))
        path, _, query = request.path.partition("?")
        if path != "/stream":
            status, ctype, body = self.routes.handle(request.path, token)
            return response(status, ctype, body)
        sub = self.hub.parse(query, "ws")
        self.policy.check_origin(single_header(headers, "Origin"), host=host)
        self.policy.check_token(sub.token or token)
        reservation = self.hub.reserve(sub)
        try:
            conn.take_ticket(self.policy)
        except Refusal:
            reservation.release()
            raise
        conn.relay_reservation = reservation
        conn.relay_sub = sub
        return None

    # -- a connection --------------------------------------------------------------------

    async def _handler(self, conn: ServerConnection) -> None:
        assert isinstance(conn, RelayConnection)
        sub, reservation = conn.relay_sub, conn.relay_reservation
        if sub is None or reservation is None:  # pragma: no cover - process_request sets them
            await conn.close(1011, "internal error")
            return
        peer = peer_name(conn)
        set_send_buffer(conn.transport, self.send_buffer)
        sink = WebSocketSink(conn, peer)
        handle: Subscriber | None = None
        self.connections += 1
        try:
            sink.control(self.hub.hello(sub))
            handle = self.hub.subscribe(sub, sink, reservation=reservation)
            async with asyncio.TaskGroup() as tg:
                tasks = [tg.create_task(self._read(conn, sink), name=f"ws-read-{peer}")]
                catch_up = self._catch_up(conn, sink, handle)
                tasks.append(tg.create_task(catch_up, name=f"ws-catch-up-{peer}"))
                await sink.ended.wait()
                self.hub.unsubscribe(handle)
                await close_as_asked(conn, sink.close_request)
                for task in tasks:
                    task.cancel()
                sink.catch_up_wanted.set()  # ends the catch-up loop even if not cancelled
        finally:
            if handle is not None:
                self.hub.unsubscribe(handle)
            conn.release_slots()
            self.connections -= 1

    async def _read(self, conn: ServerConnection, sink: WebSocketSink) -> None:
        """Client messages: ``ping`` is answered (while the client reads its answers);
        anything else is ignored. Parsed with a depth bound; the pong echoes ``t`` only
        when it is a number."""
        try:
            async for message in conn:
                if not isinstance(message, str) or '"ping"' not in message:
                    continue
                try:
                    request = loads_bounded(message)
                except ValueError:  # malformed or too deep: not a ping
                    continue
                if not isinstance(request, dict) or request.get("type") != "ping":
                    continue
                if not sink.reply(messages.pong(request, self.clock())):
                    self.pongs_dropped += 1
        except ConnectionClosed:
            pass
        finally:
            sink.ended.set()

    async def _catch_up(
        self, conn: ServerConnection, sink: WebSocketSink, handle: Subscriber
    ) -> None:
        """Sequential subscribers and prerolls: work through the ring backlog as the
        transport drains."""
        while not sink.ended.is_set():
            await sink.catch_up_wanted.wait()
            sink.catch_up_wanted.clear()
            while not self.hub.catch_up(handle):
                if handle.state == "closed":
                    return
                if handle.paced:  # the hub asks again after its next frame
                    break
                await self._writable(conn, sink)

    @staticmethod
    async def _writable(conn: ServerConnection, sink: WebSocketSink) -> None:
        drain: Any = getattr(conn, "drain", None)
        if drain is not None and not sink.can_write():
            # asyncio.timeout, not wait_for: Python 3.11's wait_for swallows a
            # cancellation that arrives as the drain completes, and the handler's task
            # group would then wait for this task for ever (a shutdown cut short)
            with contextlib.suppress(TimeoutError, ConnectionError):
                async with asyncio.timeout(0.25):
                    await drain()
        if not sink.can_write():
            await asyncio.sleep(0.005)
        else:
            await asyncio.sleep(0)
