"""The Foxglove live view: the Foxglove WebSocket protocol on the relay's own server.

``ws://HOST:PORT/`` (default port 8765, Foxglove's), subprotocol
``foxglove.websocket.v1`` (relay/render/foxglove.py has the messages). A client is
admitted as a ``/stream`` subscriber is (relay.publish.wsconn, relay.security): a slot
from the moment it is accepted, then at the handshake the Host, the options in the URL's
query (``heading``, ``rate``, ``avatar``, ``token``: HTTP 400 naming a bad one), the
subprotocol (400 without it), the Origin, the token (``token`` option or
``Authorization: Bearer``) and a subscribed connection's slot (503 at the limits).

Then the relay sends ``serverInfo`` and one ``advertise`` of its three channels (``/tf``,
``/skeleton``, ``/source``). Each ``subscribe`` of a channel becomes one hub subscriber
(relay.hub) with the channel's variant (format ``foxglove``): the hub renders each
channel once per frame for every client, writes it only to clients under their write
bound, counts what a slow one misses (its ``dropped`` in ``/api/status`` and here) and
its stall watchdog closes one stuck too long (1013). A :class:`FoxgloveSubscription`
puts the client's own head (the WebSocket header, the opcode, its subscription id)
before the shared payload and writes both to the transport, so nothing waits on a
client. ``unsubscribe`` ends the hub subscriber; a client may not reuse an id that is
active, nor subscribe a channel twice (the spec's rules).

What a client sends is bounded: one message at most ``policy.max_message_bytes`` (bigger:
closed with 1009), JSON parsed with a depth bound, at most :data:`MAX_ENTRIES`
subscriptions per message, at most one ``status`` answer per message and only while
the client reads (the rest are counted in ``statuses_dropped``). Anything the relay does
not do (client publishing, parameters, services, assets, unknown ops, binary messages)
is answered with a warning ``status`` and counted by kind, never a traceback.

Why not the ``foxglove-sdk`` package: its server runs in a thread of its own (a Rust
runtime) with its own listening socket, so it cannot apply the relay's admission (Host,
Origin, tokens, slots), its queues are per message count (1,024 by default, oldest
dropped) rather than a byte bound with drops the hub counts, the relay's stall watchdog
cannot close its clients, and a message is built from Python objects per frame (about
150 us for the 59 transforms of one ``/tf`` before it is encoded). Here each channel is
one more variant of the hub: the same write path, limits and counters as every other
subscriber.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import ssl as ssl_module
import time
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from urllib.parse import parse_qsl

from websockets.asyncio.server import Server, ServerConnection
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from relay import __version__
from relay.errors import Refusal, SubscriptionError
from relay.hub import Hub, Sink, Subscriber
from relay.jsonbound import loads_bounded
from relay.logs import RateLimitedLog
from relay.publish.http import bearer, single_header
from relay.publish.tcp import set_send_buffer
from relay.publish.websocket import WebSocketSink
from relay.publish.wsconn import (
    RelayConnection,
    RelayServer,
    close_as_asked,
    peer_name,
)
from relay.render import foxglove as fg
from relay.render.ros import FrameNames
from relay.security import AccessPolicy
from relay.subscription import Rendering, Subscription

logger = logging.getLogger(__name__)

DEFAULT_PORT = 8765
DEFAULT_WRITE_LIMIT = 1024 * 1024
"""Bytes a client's transport may hold before it misses messages: about 30 frames of
``/tf`` and ``/skeleton`` (a quarter second at 120 Hz) for a viewer on a network."""
OPTIONS = ("heading", "rate", "avatar", "token")
"""What the configuration and a client's URL query may set."""
SOURCE_RATE = 1.0
"""``/source`` messages a second while frames flow (besides every state change)."""
MAX_ENTRIES = 16
"""Subscriptions (or ids to unsubscribe) one message may hold."""
_UNSUPPORTED = {
    "advertise": "client publishing",
    "unadvertise": "client publishing",
    "getParameters": "parameters",
    "setParameters": "parameters",
    "subscribeParameterUpdates": "parameters",
    "unsubscribeParameterUpdates": "parameters",
    "subscribeConnectionGraph": "the connection graph",
    "unsubscribeConnectionGraph": "the connection graph",
    "fetchAsset": "assets",
}
"""Client operations of the spec that need a capability the relay does not declare."""
_BINARY = "binary messages (client publishing) are not supported: no such capability"


class FoxgloveSubscription(Sink):
    """One client's subscription to one channel: the hub's sink (relay.hub.sink)."""

    def __init__(self, client: WebSocketSink, subscription_id: int, channel: fg.Channel) -> None:
        self.client = client
        self.id = subscription_id
        self.channel = channel
        self.framing = fg.framing(channel.kind)
        self.peer = f"{client.peer} foxglove {channel.topic}"
        self.handle: Subscriber | None = None
        self._send = client.write_unchecked

    def can_write(self) -> bool:
        return self.client.can_write()

    def write_unchecked(self, data: bytes) -> None:
        """A payload, right after ``can_write()``: this client's head, then the payload."""
        self._send(fg.message_head(self.id, len(data)) + data)

    def write(self, data: bytes) -> None:
        """A payload at any time (``/source`` states): dropped unless the client is open."""
        self.client.write(fg.message_head(self.id, len(data)) + data)

    def is_gone(self) -> bool:
        return self.client.is_gone()

    def close(self, code: int, reason: str) -> None:
        """The hub ends it (stall watchdog, shutdown): the whole connection closes."""
        self.client.close(code, reason)


@dataclass(eq=False)
class _Client:
    """One connection and its subscriptions by id."""

    conn: RelayConnection
    sink: WebSocketSink
    base: Subscription
    subscriptions: dict[int, FoxgloveSubscription]


class FoxglovePublisher(RelayServer):
    """Serves Foxglove clients (see the module docstring)."""

    def __init__(
        self,
        hub: Hub,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        *,
        policy: AccessPolicy | None = None,
        options: str | Mapping[str, str] = "",
        ssl: ssl_module.SSLContext | None = None,
        name: str = "relay",
        write_limit: int = DEFAULT_WRITE_LIMIT,
        ping_interval: float | None = 20.0,
        close_timeout: float = 2.0,
        send_buffer: int | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        """``options``: the defaults of every client (``heading``, ``rate``, ``avatar``;
        a client's URL query overrides them), checked now: SubscriptionError names a bad
        one. ``write_limit``: bytes a client's transport may hold before it misses
        messages; ``send_buffer``: SO_SNDBUF per connection (None: kernel autotuning)."""
        self.hub = hub
        self.host = host
        self.port = port
        self.policy = policy or AccessPolicy()
        self.ssl = ssl
        self.name = name
        self.write_limit = write_limit
        self.ping_interval = ping_interval
        self.close_timeout = close_timeout
        self.send_buffer = send_buffer
        self.clock = clock
        self.names = FrameNames()
        """Avatar prefixes, shared by the channels of every client."""
        self.options = _pairs(options)
        self.parse("")  # a bad configured option fails here, not at the first client
        self._server: Server | None = None
        self._connections: set[RelayConnection] = set()
        self._clients: set[_Client] = set()
        self.connections = 0
        """Clients connected now (past the handshake)."""
        self.refused = 0
        """Handshakes refused (Host, options, subprotocol, Origin, token, limits)."""
        self.client_errors: Counter[str] = Counter()
        """Client messages refused or ignored, by kind."""
        self.statuses_dropped = 0
        """Status answers not written because the client was not reading."""
        self.ended: Counter[str] = Counter()
        """``sent`` and ``dropped`` of the subscriptions that have ended."""
        self._log = RateLimitedLog(logger, logging.INFO, window=10.0, burst=5)

    @property
    def url(self) -> str:
        scheme = "wss" if self.ssl else "ws"
        return f"{scheme}://{self._netloc()}/"

    # -- options --------------------------------------------------------------------------

    def parse(self, query: str) -> Subscription:
        """The configured options with a client's query over them, as the ``ros``
        subscription every channel of the client derives from (SubscriptionError)."""
        given = _pairs(query)
        for key in given:
            if key not in OPTIONS:
                raise SubscriptionError(key, given[key], f"the Foxglove view takes {OPTIONS}")
        merged = {**self.options, **given}
        fixed = {"format": "json", "coords": "ros", "fields": "position,quaternion"}
        return self.hub.parse({**merged, **fixed}, "foxglove")

    def channel_subscription(self, base: Subscription, channel: fg.Channel) -> Subscription:
        """A channel's subscription: its variant (format ``foxglove``), the client's
        rate (``/source``: at most :data:`SOURCE_RATE`) and avatar filter."""
        rendering = fg.FoxgloveRendering(channel.kind, base.contract.heading, self.names)
        rate = base.rate
        if channel.kind == "source":
            rate = SOURCE_RATE if rate is None else min(rate, SOURCE_RATE)
        shown = tuple((k, v) for k, v in base.options if k in OPTIONS)
        return replace(
            base,
            format="foxglove",
            bones=None,
            bone_names=None,
            fields=(),
            rate=rate,
            rendering=Rendering(foxglove=rendering),
            options=(("channel", channel.topic), *shown),
        )

    # -- the server -----------------------------------------------------------------------

    async def start(self) -> None:
        """Bind and start accepting; ``port`` is the real one afterwards (port 0)."""
        await self._bind(
            self._handler,
            self._process_request,
            name="_FoxgloveConnection",
            subprotocols=[fg.SUBPROTOCOL],  # type: ignore[list-item]
        )
        logger.info("Foxglove live view on %s", self.url)

    # -- accepting and the handshake ------------------------------------------------------

    def _process_request(self, conn: ServerConnection, request: Request) -> Response | None:
        assert isinstance(conn, RelayConnection)
        try:
            self._admit(conn, request)
        except (SubscriptionError, Refusal) as exc:
            return self._refusal(conn, exc, ("Foxglove client", "Foxglove client"))
        return None

    def _admit(self, conn: RelayConnection, request: Request) -> None:
        """The checks of one handshake, in order (Refusal or SubscriptionError)."""
        conn.check_refused()
        headers = request.headers
        host = single_header(headers, "Host")
        self.policy.check_host(host)
        path, _, query = request.path.partition("?")
        if path != "/":
            raise Refusal(404, f"the Foxglove live view is at / (asked for {path[:80]!r})", "path")
        sub = self.parse(query)
        offered = ",".join(headers.get_all("Sec-WebSocket-Protocol"))
        if fg.SUBPROTOCOL not in (p.strip() for p in offered.split(",")):
            self.policy.refuse("subprotocol")
            raise Refusal(
                400, f"a Foxglove client asks for the subprotocol {fg.SUBPROTOCOL}", "subprotocol"
            )
        self.policy.check_origin(single_header(headers, "Origin"), host=host)
        self.policy.check_token(sub.token or bearer(single_header(headers, "Authorization")))
        conn.take_ticket(self.policy)
        conn.relay_sub = sub

    # -- a connection ---------------------------------------------------------------------

    async def _handler(self, conn: ServerConnection) -> None:
        assert isinstance(conn, RelayConnection)
        base = conn.relay_sub
        if base is None:  # pragma: no cover - process_request sets it
            await conn.close(1011, "internal error")
            return
        peer = peer_name(conn)
        set_send_buffer(conn.transport, self.send_buffer)
        sink = WebSocketSink(conn, peer)
        client = _Client(conn, sink, base, {})
        self._clients.add(client)
        self.connections += 1
        try:
            metadata = {"relay": __version__, "coords": "ros", "world_frame": "mocap"}
            sink.control(fg.server_info(self.name, self.hub.session, metadata))
            sink.control(fg.advertise())
            read = asyncio.create_task(self._read(client), name=f"foxglove-read-{peer}")
            try:
                await sink.ended.wait()
                self._unsubscribe_all(client)
                await close_as_asked(conn, sink.close_request)
            finally:
                read.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await read
        finally:
            self._unsubscribe_all(client)
            self._clients.discard(client)
            conn.release_slots()
            self.connections -= 1

    async def _read(self, client: _Client) -> None:
        """The client's messages until it closes (then the connection ends)."""
        try:
            async for message in client.conn:
                if isinstance(message, str):
                    self._on_text(client, message)
                else:
                    self._problem(client, "binary", _BINARY)
        except ConnectionClosed:
            pass
        finally:
            client.sink.ended.set()

    def _on_text(self, client: _Client, text: str) -> None:
        try:
            message = loads_bounded(text)
        except ValueError:  # malformed or too deep
            self._problem(client, "malformed", "a message that is not JSON (or nests too deep)")
            return
        op = message.get("op") if isinstance(message, dict) else None
        if not isinstance(message, dict) or not isinstance(op, str):
            self._problem(client, "malformed", 'a message without an "op"')
        elif op == "subscribe":
            self._subscribe(client, message.get("subscriptions"))
        elif op == "unsubscribe":
            self._unsubscribe(client, message.get("subscriptionIds"))
        elif op in _UNSUPPORTED:
            what = _UNSUPPORTED[op]
            self._problem(client, "unsupported", f"{op!r}: the relay does not offer {what}")
        else:
            self._problem(client, "unknown_op", f"unknown op {op[:40]!r}")

    def _subscribe(self, client: _Client, entries: object) -> None:
        if not isinstance(entries, list):
            self._problem(client, "malformed", 'subscribe without a "subscriptions" list')
            return
        problems: list[str] = []
        if len(entries) > MAX_ENTRIES:
            problems.append(f"{len(entries)} subscriptions in one message (at most {MAX_ENTRIES})")
            entries = entries[:MAX_ENTRIES]
        for entry in entries:
            why = self._subscribe_one(client, entry)
            if why is not None:
                problems.append(why)
        if problems:
            self._problem(client, "subscribe", "; ".join(problems), fg.ERROR)

    def _subscribe_one(self, client: _Client, entry: object) -> str | None:
        """Subscribe one ``{"id", "channelId"}``; what was wrong with it, or None."""
        sid = entry.get("id") if isinstance(entry, dict) else None
        cid = entry.get("channelId") if isinstance(entry, dict) else None
        if not _u32(sid) or not _u32(cid):
            return f"{str(entry)[:60]} is not an id and a channelId (whole numbers below 2**32)"
        assert isinstance(sid, int) and isinstance(cid, int)
        channel = next((c for c in fg.CHANNELS if c.id == cid), None)
        if channel is None:
            return f"no channel {cid} (advertised: {[c.id for c in fg.CHANNELS]})"
        if sid in client.subscriptions:
            return f"subscription id {sid} is in use: unsubscribe it first"
        for other in client.subscriptions.values():
            if other.channel is channel:
                return f"channel {cid} ({channel.topic}) is subscribed already as {other.id}"
        sub = self.channel_subscription(client.base, channel)
        try:
            reservation = self.hub.reserve(sub)
        except Refusal as exc:
            return f"channel {cid} ({channel.topic}): {exc.reason}"
        sink = FoxgloveSubscription(client.sink, sid, channel)
        client.subscriptions[sid] = sink
        sink.handle = self.hub.subscribe(sub, sink, reservation=reservation)
        if channel.kind == "source" and sink.can_write():
            sink.write(self._source_now())
        return None

    def _source_now(self) -> bytes:
        """The source's state now, for a client that just subscribed ``/source``."""
        hub = self.hub
        return fg.source_payload(
            self.clock(),
            hub.state.value,
            detail=hub.state_detail,
            kind=hub.source_kind,
            rate_hz=hub.rate_hz(),
        )

    def _unsubscribe(self, client: _Client, ids: object) -> None:
        if not isinstance(ids, list):
            self._problem(client, "malformed", 'unsubscribe without a "subscriptionIds" list')
            return
        unknown = []
        for sid in ids[:MAX_ENTRIES]:
            sink = client.subscriptions.pop(sid, None) if _u32(sid) else None
            if sink is None:
                unknown.append(str(sid)[:20])
            else:
                self._end(sink)
        if unknown or len(ids) > MAX_ENTRIES:
            more = f" (only the first {MAX_ENTRIES} read)" if len(ids) > MAX_ENTRIES else ""
            self._problem(client, "unsubscribe", f"no subscription {', '.join(unknown)}{more}")

    def _end(self, sink: FoxgloveSubscription) -> None:
        handle, sink.handle = sink.handle, None
        if handle is not None:
            self.ended["sent"] += handle.sent
            self.ended["dropped"] += handle.dropped + self.hub.pending_dropped(handle)
            self.hub.unsubscribe(handle)

    def _unsubscribe_all(self, client: _Client) -> None:
        for sink in client.subscriptions.values():
            self._end(sink)
        client.subscriptions.clear()

    def _problem(self, client: _Client, kind: str, text: str, level: int = fg.WARNING) -> None:
        """Count a client message refused or ignored and tell the client, if it reads."""
        self.client_errors[kind] += 1
        self._log.log(kind, "Foxglove client %s: %s", client.sink.peer, text)
        if not client.sink.reply(fg.status(level, text)):
            self.statuses_dropped += 1

    # -- statistics -----------------------------------------------------------------------

    def statistics(self) -> dict[str, object]:
        """For ``/api/status``: clients, subscriptions by topic, messages sent and
        dropped (those of the hub's subscribers, ended ones included), refusals."""
        topics: Counter[str] = Counter()
        sent, dropped = self.ended["sent"], self.ended["dropped"]
        for client in self._clients:
            for sink in client.subscriptions.values():
                topics[sink.channel.topic] += 1
                if sink.handle is not None:
                    sent += sink.handle.sent
                    dropped += sink.handle.dropped + self.hub.pending_dropped(sink.handle)
        return {
            "url": self.url,
            "connections": self.connections,
            "subscriptions": dict(topics),
            "sent": sent,
            "dropped": dropped,
            "refused": self.refused,
            "client_errors": dict(self.client_errors),
            "statuses_dropped": self.statuses_dropped,
        }


def _u32(value: object) -> bool:
    return type(value) is int and 0 <= value <= fg.MAX_SUBSCRIPTION_ID


def _pairs(options: str | Mapping[str, str]) -> dict[str, str]:
    """Options as a mapping; a key given twice is refused (SubscriptionError)."""
    if not isinstance(options, str):
        return {str(k): str(v) for k, v in options.items()}
    out: dict[str, str] = {}
    for key, value in parse_qsl(options, keep_blank_values=True):
        if key in out:
            raise SubscriptionError(key, value, "give each option once")
        out[key] = value
    return out
