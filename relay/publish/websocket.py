"""WebSocket publishing and the HTTP routes on the same port (subscriber-api.md 2 and 4).

``ws://HOST:PORT/stream?OPTIONS``. The handshake is where a client is refused, before any
data flows: ``process_request`` parses the options (HTTP 400 naming the bad option),
checks the Origin and the token (``token`` option or ``Authorization: Bearer``) and takes a
connection slot from the :class:`~relay.security.AccessPolicy`. Other paths are the HTTP
routes of :mod:`relay.publish.http`.

Frames do not go through ``Connection.send()``. The hub writes one prebuilt WebSocket
frame (``formats.websocket_frame``: unmasked, unfragmented, uncompressed) straight to each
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
import http
import inspect
import logging
import random
import ssl as ssl_module
import time
from collections.abc import Callable, Mapping
from email.utils import formatdate
from pathlib import Path
from typing import Any

import orjson
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response
from websockets.protocol import OPEN

from relay import formats
from relay.fanout import DirectPath
from relay.hub import Hub, Subscriber
from relay.publish.http import DEFAULT_STATIC, HttpRoutes, json_reply
from relay.publish.tcp import set_send_buffer
from relay.readinto import ReadInto
from relay.security import AccessPolicy, Refusal, Ticket
from relay.subscription import Subscription, SubscriptionError

logger = logging.getLogger(__name__)

DEFAULT_WRITE_LIMIT = 256 * 1024
"""Bytes a connection's transport may hold before it misses frames (~25 json frames)."""


class _RelayConnection(ServerConnection, ReadInto):
    """A ServerConnection that keeps its sink's ``ok`` flag current.

    Everything that can change whether a prebuilt frame may be written goes through one
    of these methods: flow control (``pause_writing``/``resume_writing``), bytes or EOF
    from the peer (a close frame makes the state CLOSING), anything the protocol sends
    (``send_data``: our close, a failure's close frame) and the end of the connection.
    So ``can_write()`` reads one attribute instead of asking four objects every frame."""

    relay_sink: WebSocketSink | None = None

    def _refresh(self) -> None:
        sink = self.relay_sink
        if sink is not None:
            sink.ok = (
                not self.paused
                and self.send_in_progress is None
                and self.protocol.state is OPEN
                and not self.transport.is_closing()
            )
            if sink.direct_path is not None:
                sink.direct_path.stop()  # rechecked before the next direct write

    def send_data(self) -> None:
        super().send_data()
        self._refresh()

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        self._refresh()

    def eof_received(self) -> None:
        super().eof_received()
        self._refresh()

    def pause_writing(self) -> None:
        super().pause_writing()
        self._refresh()

    def resume_writing(self) -> None:
        super().resume_writing()
        self._refresh()

    def connection_lost(self, exc: Exception | None) -> None:
        super().connection_lost(exc)
        self._refresh()

    def start_keepalive(self) -> None:
        """websockets' keepalive, its first ping at a random point of the first interval.

        Connections opened together (every dashboard reconnecting after a restart, or a
        load test) would otherwise ping, and hear their pongs, in the same second every
        ``ping_interval``, for as long as they live, and each ping and pong ends the
        connection's direct path until the next frame. With 1,000 of them the relay skipped
        frames in the seconds after each round: a 60 s soak at 1,000 subscribers
        delivered 84-85% of frames with websockets' own timing, 91-94% staggered."""
        if self.ping_interval is not None:
            self.keepalive_task = self.loop.create_task(
                self._staggered_keepalive(random.uniform(0.0, self.ping_interval))
            )

    async def _staggered_keepalive(self, offset: float) -> None:
        await asyncio.sleep(offset)
        await self.keepalive()


class WebSocketSink:
    """The hub's view of one WebSocket connection: direct writes of prebuilt frames."""

    framing = formats.WEBSOCKET
    __slots__ = (
        "_closing",
        "_conn",
        "_protocol",
        "_transport",
        "catch_up_wanted",
        "close_request",
        "direct_path",
        "ended",
        "ok",
        "peer",
        "write_unchecked",
    )

    def __init__(self, conn: ServerConnection, peer: str) -> None:
        self._conn = conn
        self._protocol = conn.protocol
        self._transport = conn.transport
        self._closing = self._transport.is_closing
        self.peer = peer
        self.catch_up_wanted = asyncio.Event()
        self.ended = asyncio.Event()
        self.close_request: tuple[int, str] | None = None
        self.ok = False
        """Open, no fragmented send in progress, transport buffer under its bound: kept
        current by :class:`_RelayConnection` (the server's ``write_limit`` is the bound:
        the transport pauses the connection as soon as its buffer goes above it, and
        resumes it below a quarter)."""
        self.direct_path = DirectPath.of(self._transport, self.can_write)
        """The socket for the hub's C fan-out (None: TLS, or the module not built)."""
        self.write_unchecked: Callable[[bytes], None] = (
            self._transport.write if self.direct_path is None else self.direct_path.handoff
        )
        """For frames, right after ``can_write()`` said yes (the hub's inner loop): the
        transport's own write, one Python call less per subscriber and frame (with a
        direct path, one that also ends direct writes until the transport is empty)."""
        if isinstance(conn, _RelayConnection):
            conn.relay_sink = self
            conn._refresh()
        else:  # pragma: no cover - the publisher always builds _RelayConnection
            self.ok = conn.protocol.state is OPEN

    def can_write(self) -> bool:
        """May a prebuilt frame be written now (see ``ok``)? ``is_closing`` covers a
        transport that failed a send and has not told the connection yet."""
        return self.ok and not self._closing()

    def write(self, data: bytes) -> None:
        """Write one whole, prebuilt frame (dropped if the connection is not open)."""
        if self.direct_path is not None:
            self.direct_path.stop()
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
        """Asked by the hub (stall watchdog, shutdown): the connection's task closes it."""
        if self.close_request is None:
            self.close_request = (code, reason)
        self.ended.set()

    def request_catch_up(self) -> None:
        self.catch_up_wanted.set()

    def control(self, message: dict[str, object]) -> None:
        """A JSON text message (hello, pong) through the same direct path."""
        self.write(formats.websocket_frame(orjson.dumps(message), text=True))


def _response(status: int, content_type: str, body: bytes) -> Response:
    headers = Headers(
        [
            ("Date", formatdate(usegmt=True)),
            ("Connection", "close"),
            ("Content-Length", str(len(body))),
            ("Content-Type", content_type),
            ("Cache-Control", "no-store"),
        ]
    )
    return Response(status, http.HTTPStatus(status).phrase, headers, body)


def _bearer(value: str | None) -> str | None:
    if value and value[:7].lower() == "bearer ":
        return value[7:].strip() or None
    return None


class WebSocketPublisher:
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
        self.routes = HttpRoutes(hub, static_dir=static_dir, status_extra=status_extra)
        self._pending: dict[ServerConnection, tuple[Subscription, Ticket]] = {}
        self._server: Server | None = None
        self._origin_takes_host = "host" in inspect.signature(self.policy.check_origin).parameters
        self.connections = 0
        self.refused = 0

    @property
    def url(self) -> str:
        scheme = "wss" if self.ssl else "ws"
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{scheme}://{host}:{self.port}/stream"

    @property
    def http_url(self) -> str:
        scheme = "https" if self.ssl else "http"
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{scheme}://{host}:{self.port}/"

    async def start(self) -> None:
        """Bind and start accepting; ``port`` is the real one afterwards (port 0)."""
        self._server = await serve(
            self._handler,
            self.host,
            self.port,
            compression=None,
            process_request=self._process_request,
            process_response=self._process_response,
            max_size=self.policy.max_message_bytes,
            write_limit=self.write_limit,
            ping_interval=self.ping_interval,
            ping_timeout=self.ping_interval,
            close_timeout=self.close_timeout,
            ssl=self.ssl,
            create_connection=_RelayConnection,
        )
        sock = self._server.sockets[0]
        self.port = int(sock.getsockname()[1])
        logger.info("WebSocket and HTTP on %s (dashboard %s)", self.url, self.http_url)

    async def serve_forever(self) -> None:
        """Start (if needed) and serve until cancelled; then close every connection."""
        if self._server is None:
            await self.start()
        assert self._server is not None
        try:
            await self._server.wait_closed()
        finally:
            await self.close()

    def stop_accepting(self) -> None:
        """Close the listening socket only; open connections stay until :meth:`close`,
        which sends their 1001s."""
        if self._server is not None:
            self._server.server.close()

    async def close(self) -> None:
        """Stop accepting and close every connection with 1001."""
        server = self._server
        if server is not None:
            server.close(close_connections=True)
            await server.wait_closed()
        for _sub, ticket in self._pending.values():
            ticket.release()
        self._pending.clear()

    # -- handshake -----------------------------------------------------------------------

    def _refuse(self, status: int, body: Mapping[str, object]) -> Response:
        self.refused += 1
        return _response(*json_reply(status, body))

    def _process_request(self, conn: ServerConnection, request: Request) -> Response | None:
        path, _, query = request.path.partition("?")
        if path != "/stream":
            status, ctype, body = self.routes.handle(request.path)
            return _response(status, ctype, body)
        try:
            sub = self.hub.parse(query, "ws")
        except SubscriptionError as exc:
            logger.info("refused a WebSocket subscriber: %s", exc)
            return self._refuse(400, exc.to_dict())
        headers = request.headers
        peer = conn.remote_address[0] if conn.remote_address else ""
        try:
            origin = headers.get("Origin")
            if self._origin_takes_host:
                check: Any = self.policy.check_origin
                check(origin, host=headers.get("Host"))
            else:
                self.policy.check_origin(origin)
            self.policy.check_token(sub.token or _bearer(headers.get("Authorization")))
            ticket = self.policy.admit(str(peer))
        except Refusal as exc:
            logger.info("refused a WebSocket subscriber from %s: %s", peer, exc.reason)
            error = {"type": "error", "status": exc.status, "message": exc.reason}
            return self._refuse(exc.status, error)
        self._pending[conn] = (sub, ticket)
        return None

    def _process_response(
        self, conn: ServerConnection, request: Request, response: Response
    ) -> Response | None:
        if response.status_code != 101:
            pending = self._pending.pop(conn, None)
            if pending is not None:  # the handshake failed after our checks
                pending[1].release()
        return None

    # -- a connection --------------------------------------------------------------------

    async def _handler(self, conn: ServerConnection) -> None:
        pending = self._pending.pop(conn, None)
        if pending is None:  # pragma: no cover - process_request always registers it
            await conn.close(1011, "internal error")
            return
        sub, ticket = pending
        peer = ":".join(str(p) for p in (conn.remote_address or ())[:2])
        set_send_buffer(conn.transport, self.send_buffer)
        sink = WebSocketSink(conn, peer)
        handle: Subscriber | None = None
        self.connections += 1
        try:
            sink.control(self.hub.hello(sub))
            handle = self.hub.subscribe(sub, sink)
            async with asyncio.TaskGroup() as tg:
                tasks = [tg.create_task(self._read(conn, sink), name=f"ws-read-{peer}")]
                if sub.policy == "sequential":
                    catch_up = self._catch_up(conn, sink, handle)
                    tasks.append(tg.create_task(catch_up, name=f"ws-catch-up-{peer}"))
                await sink.ended.wait()
                self.hub.unsubscribe(handle)
                if sink.close_request is not None:
                    code, reason = sink.close_request
                    await conn.close(code, reason)
                for task in tasks:
                    task.cancel()
        finally:
            if handle is not None:
                self.hub.unsubscribe(handle)
            ticket.release()
            self.connections -= 1

    async def _read(self, conn: ServerConnection, sink: WebSocketSink) -> None:
        """Client messages: ``ping`` is answered; anything else is ignored."""
        try:
            async for message in conn:
                if not isinstance(message, str) or '"ping"' not in message:
                    continue
                try:
                    request = orjson.loads(message)
                except orjson.JSONDecodeError:
                    continue
                if isinstance(request, dict) and request.get("type") == "ping":
                    sink.control({"type": "pong", "t": request.get("t"), "relay_t": self.clock()})
        except ConnectionClosed:
            pass
        finally:
            sink.ended.set()

    async def _catch_up(
        self, conn: ServerConnection, sink: WebSocketSink, handle: Subscriber
    ) -> None:
        """Sequential subscribers: work through the ring backlog as the transport drains."""
        while True:
            await sink.catch_up_wanted.wait()
            sink.catch_up_wanted.clear()
            while not self.hub.catch_up(handle):
                if handle.state == "closed":
                    return
                await self._writable(conn, sink)

    @staticmethod
    async def _writable(conn: ServerConnection, sink: WebSocketSink) -> None:
        drain: Any = getattr(conn, "drain", None)
        if drain is not None and not sink.can_write():
            with contextlib.suppress(TimeoutError, ConnectionError):
                await asyncio.wait_for(drain(), 0.25)
        if not sink.can_write():
            await asyncio.sleep(0.005)
        else:
            await asyncio.sleep(0)
