"""What every publisher on websockets' server shares: the connection and its admission.

Used by the WebSocket publisher (``/stream``, relay.publish.websocket) and the Foxglove
live view (relay.publish.foxglove), so that a client is admitted the same way on both:

- :class:`RelayConnection` takes a slot among the connections that have not subscribed
  yet as soon as it is accepted (:meth:`RelayConnection.take_hold`: ``AccessPolicy.hold``,
  or a refusal answered when its request comes and an abort soon if it sends none),
  turns it into a subscribed connection's ticket (:meth:`RelayConnection.take_ticket`)
  and gives back whatever it holds in ``connection_lost``, the one path every connection
  takes out, however the peer leaves (FIN, RST, garbage, mid-handshake);
- it bounds what a client can make the relay hold: while its transport is over its write
  bound, its socket is not read (pings cannot queue pongs without bound), and a close
  the peer never takes ends in an abort (:meth:`RelayConnection.abort_after`);
- it bounds what a client can make the relay do: every frame it sends takes a token of
  its message budget (relay.budget); beyond it a message is ignored unparsed and
  counted, the socket is not read until the budget refills (each read no bigger than
  the budget left allows), and a client that keeps exceeding it is closed with 1008;
- the policy's limits are read when the connection is accepted (``max_message_bytes``
  and the budget), so that a reload applies to the connections that come after it;
- it keeps its sink's ``ok`` flag current (open, no fragmented send in progress, under
  its write bound), so that the hub's write path reads one attribute per frame;
- the peer's address and name (the handshake's header helpers are in relay.publish.http);
- :class:`RelayServer`, the listening side both publishers share: websockets' server
  bound with :class:`RelayConnection` (compression off, the policy's message bound, the
  publisher's write bound and timeouts), handshakes a few at a time
  (relay.publish.turnstile), stopping accepting, closing every connection with 1001
  (aborted when the peer never takes the close); :func:`close_as_asked`.

The checks (Host, Origin, token, the slot pools) are relay.security's."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import random
import ssl as ssl_module
from collections.abc import Awaitable, Callable, Sequence
from typing import TYPE_CHECKING, ClassVar, Protocol

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.frames import Frame, Opcode
from websockets.http11 import Request, Response
from websockets.protocol import CONNECTING, OPEN, Event
from websockets.typing import Subprotocol

from relay.budget import MessageBudget
from relay.errors import Refusal, SubscriptionError
from relay.gcpolicy import let_go, nothing, untraced
from relay.publish.http import json_reply, response
from relay.publish.turnstile import ACCEPT_BATCH, Turnstile, widen_queue
from relay.readinto import ReadInto, read_buffer
from relay.security import AccessPolicy, Hold, Ticket

_log = logging.getLogger(__name__)

if TYPE_CHECKING:
    from relay.fanout import DirectPath
    from relay.hub import Reservation
    from relay.subscription import Subscription

REFUSED_GRACE = 2.0
"""Seconds a connection refused when accepted has to send its request and read the 503."""
CLOSE_GRACE = 1.0
"""Seconds a close may take (the close frame written, the peer's answer read) before the
transport is aborted: a peer that reads nothing would otherwise keep it forever."""
CLOSE_POLICY = 1008
"""The close code of a client that keeps sending beyond its message budget."""
_WHOLE_MESSAGES = (Opcode.TEXT, Opcode.BINARY)


class Acceptor(Protocol):
    """A publisher, told of every connection its server accepts."""

    def accepted(self, conn: RelayConnection) -> None: ...


class WriteFlag(Protocol):
    """What a connection keeps current on its sink (relay.publish.websocket.WebSocketSink)."""

    ok: bool
    direct_path: DirectPath | None

    def detach(self) -> None:
        """The connection has ended: write nowhere, hold no reference to itself."""


class RelayConnection(ServerConnection, ReadInto):
    """A ServerConnection that holds its slot, bounds its reading and keeps its sink's
    ``ok`` flag current.

    Everything that can change whether a prebuilt frame may be written goes through one
    of these methods: flow control (``pause_writing``/``resume_writing``), bytes or EOF
    from the peer (a close frame makes the state CLOSING), anything the protocol sends
    (``send_data``: our close, a failure's close frame) and the end of the connection.
    So ``can_write()`` reads one attribute instead of asking four objects every frame.

    Reading stops while websockets' own message queue is full, the transport is over
    its write bound or the client's message budget is spent (``_reading_gate``)."""

    relay_publisher: ClassVar[Acceptor | None] = None
    """Set on the subclass each publisher makes (``type(..., (RelayConnection,), ...)``)."""
    relay_sink: WriteFlag | None = None
    relay_hold: Hold | None = None
    relay_ticket: Ticket | None = None
    relay_sub: Subscription | None = None
    relay_reservation: Reservation | None = None
    relay_refusal: Refusal | None = None
    """Refused when accepted (the waiting pools are full): answered when its request
    comes, aborted soon if it sends none."""
    relay_policy: AccessPolicy | None = None
    relay_budget: MessageBudget | None = None
    _queue_full = False
    _writes_paused = False
    _over_budget = False
    _reading_paused = False
    _abort_timer: asyncio.TimerHandle | None = None
    _budget_timer: asyncio.TimerHandle | None = None
    _budget_close: asyncio.Task[None] | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        super().connection_made(transport)
        self.recv_messages.pause = self._pause_queue
        self.recv_messages.resume = self._resume_queue
        publisher = self.relay_publisher
        if publisher is not None:
            publisher.accepted(self)

    # -- slots ---------------------------------------------------------------------------

    def take_hold(self, policy: AccessPolicy) -> None:
        """A slot among the connections that have not subscribed yet; when the pools
        refuse, the refusal is kept for its request (:meth:`check_refused`) and the
        connection is aborted after ``REFUSED_GRACE`` seconds. The policy's message
        bound and budget as they are now are this connection's."""
        self.relay_policy = policy
        self.relay_budget = policy.message_budget()
        self.protocol.max_message_size = policy.max_message_bytes
        try:
            self.relay_hold = policy.hold(peer_address(self), self.transport.abort)
        except Refusal as exc:
            self.relay_refusal = exc
            self.abort_after(REFUSED_GRACE)

    def check_refused(self) -> None:
        """Raise the refusal this connection was given when it was accepted."""
        if self.relay_refusal is not None:
            raise self.relay_refusal

    def take_ticket(self, policy: AccessPolicy) -> None:
        """Turn the hold into a subscribed connection's ticket (Refusal 503 at the
        connection limits; the hold is given back either way)."""
        hold = self.relay_hold
        self.relay_ticket = hold.admit() if hold is not None else policy.admit(peer_address(self))
        self.relay_hold = None

    def release_slots(self) -> None:
        """Give back every slot and reservation this connection holds (idempotent)."""
        for slot in (self.relay_hold, self.relay_ticket, self.relay_reservation):
            if slot is not None:
                slot.release()

    # -- reading and writing -------------------------------------------------------------

    def _pause_queue(self) -> None:
        self._queue_full = True
        self._reading_gate()

    def _resume_queue(self) -> None:
        self._queue_full = False
        self._reading_gate()

    def _reading_gate(self) -> None:
        want = self._queue_full or self._writes_paused or self._over_budget
        if want != self._reading_paused:
            self._reading_paused = want
            if want:
                self.transport.pause_reading()
            else:
                self.transport.resume_reading()

    def abort_after(self, delay: float) -> None:
        """Abort the transport in ``delay`` seconds unless the connection ends first."""
        if self._abort_timer is None and not self.connection_lost_waiter.done():
            self._abort_timer = self.loop.call_later(delay, self.transport.abort)

    def refresh(self) -> None:
        """Recompute the sink's ``ok`` flag (see the class docstring)."""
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
        self.refresh()

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        self.refresh()

    def get_buffer(self, sizehint: int) -> memoryview:
        budget = self.relay_budget
        if budget is None:
            return read_buffer()
        return read_buffer()[: budget.read_size()]

    def process_event(self, event: Event) -> None:
        """Every frame the client sends takes a token of its budget (but the pong to
        one of the relay's own keepalive pings); a whole message beyond it is ignored
        before websockets assembles it (a control frame was answered as it was parsed:
        what bounds those is that reading stops)."""
        budget = self.relay_budget
        if (
            budget is not None
            and isinstance(event, Frame)
            and not (event.opcode is Opcode.PONG and bytes(event.data) in self.pending_pings)
            and not budget.take()
        ):
            self._spent(budget)
            if event.opcode in _WHOLE_MESSAGES and event.fin:
                return
        super().process_event(event)

    def _spent(self, budget: MessageBudget) -> None:
        """A message beyond the budget: counted; reading stops until it refills; a
        client with a whole burst ignored before its bucket was full again is closed
        with 1008."""
        policy = self.relay_policy
        if policy is not None:
            policy.messages_ignored += 1
        if budget.exhausted():
            self._close_for_budget(budget)
        if not self._over_budget:
            self._over_budget = True
            self._reading_gate()
            self._budget_timer = self.loop.call_later(budget.wait(), self._refilled)

    def _refilled(self) -> None:
        budget = self.relay_budget
        wait = budget.wait() if budget is not None else 0.0
        if wait > 0.0:
            self._budget_timer = self.loop.call_later(wait, self._refilled)
            return
        self._budget_timer = None
        self._over_budget = False
        self._reading_gate()

    def _close_for_budget(self, budget: MessageBudget) -> None:
        if self._budget_close is not None or self.protocol.state is not OPEN:
            return
        reason = f"more than {budget.rate:g} messages a second"
        policy = self.relay_policy
        if policy is not None:
            policy.refuse("message_rate")
            policy.log_refusal(
                "WebSocket client", peer_address(self), f"{reason}: closed", "message_rate"
            )
        self._budget_close = self.loop.create_task(self._close_quietly(reason))
        self.abort_after(CLOSE_GRACE)

    async def _close_quietly(self, reason: str) -> None:
        with contextlib.suppress(Exception):
            await self.close(CLOSE_POLICY, reason)

    def eof_received(self) -> None:
        super().eof_received()
        if self.protocol.state is CONNECTING:
            # the peer left before its handshake ended: nothing is owed to it, and
            # waiting for the handshake's timeout would hold its slot for nothing
            self.transport.abort()
        self.refresh()

    def pause_writing(self) -> None:
        super().pause_writing()
        self._writes_paused = True
        self._reading_gate()
        self.refresh()

    def resume_writing(self) -> None:
        super().resume_writing()
        self._writes_paused = False
        self._reading_gate()
        self.refresh()

    def connection_lost(self, exc: Exception | None) -> None:
        for timer in (self._abort_timer, self._budget_timer):
            if timer is not None:
                timer.cancel()
        self._abort_timer = self._budget_timer = None
        self.release_slots()
        super().connection_lost(exc)
        self.refresh()
        # No reference cycle may outlive the connection: its objects are then freed as
        # it ends, not left to a full garbage collection, which stalls the event loop
        # in proportion to every connection that ended since the last one (a flood of
        # refused handshakes: tens of milliseconds, frames superseded for everyone)
        self.recv_messages.pause = self.recv_messages.resume = nothing
        if self.relay_sink is not None:
            self.relay_sink.detach()  # both publishers' sinks: its direct path held it
            self.relay_sink = None
        let_go(self.transport)
        self.untrace()

    def untrace(self) -> None:
        """Drop the tracebacks of the errors the connection keeps (why it was lost, why
        its parser or handshake failed): each holds the frames it was raised through,
        the connection among their locals, a cycle. Their messages stay."""
        protocol = self.protocol
        untraced(self.connection_exc, protocol.parser_exc, protocol.handshake_exc)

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


def peer_address(conn: ServerConnection) -> str:
    remote = conn.transport.get_extra_info("peername") if conn.transport else None
    return str(remote[0]) if remote else ""


def peer_name(conn: ServerConnection) -> str:
    """``host:port`` of the peer, for the logs and the tasks' names."""
    return ":".join(str(p) for p in (conn.remote_address or ())[:2])


async def close_as_asked(conn: ServerConnection, request: tuple[int, str] | None) -> None:
    """The close the hub asked for (stall watchdog, shutdown), if it asked: given
    ``CLOSE_GRACE`` seconds to complete (the sink aborts the transport after that)."""
    if request is not None:
        code, reason = request
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(CLOSE_GRACE):
                await conn.close(code, reason)


Handler = Callable[[ServerConnection], Awaitable[None]]
ProcessRequest = Callable[[ServerConnection, Request], Response | None]


class RelayServer:
    """The listening side of a publisher on websockets' server (a base: the publisher
    sets these attributes in its ``__init__``, ``_server`` None and ``_connections``
    empty, and counts its refusals in ``refused``)."""

    host: str
    port: int
    policy: AccessPolicy
    ssl: ssl_module.SSLContext | None
    write_limit: int
    ping_interval: float | None
    close_timeout: float
    refused: int
    _server: Server | None
    _connections: set[RelayConnection]
    """Every accepted connection until it is lost (handshake or not)."""
    turnstile: Turnstile | None = None
    """Lets handshakes through a few at a time; made by :meth:`_bind`, one per server."""

    async def _bind(
        self,
        handler: Handler,
        process_request: ProcessRequest,
        *,
        name: str,
        subprotocols: Sequence[Subprotocol] | None = None,
    ) -> None:
        """Bind and start accepting, each connection a :class:`RelayConnection` subclass
        named ``name`` that tells this publisher; ``port`` is the real one afterwards."""
        conn_class = type(name, (RelayConnection,), {"relay_publisher": self})
        turnstile = self.turnstile = Turnstile()

        async def in_turn(conn: ServerConnection, request: Request) -> Response | None:
            await turnstile.wait()  # a burst of handshakes goes on a few at a time
            if conn.connection_lost_waiter.done():  # gone while it waited: take no slot
                return response(503, "text/plain", b"")
            return process_request(conn, request)

        self._server = await serve(
            handler,
            self.host,
            self.port,
            compression=None,
            subprotocols=subprotocols,
            process_request=in_turn,
            max_size=self.policy.max_message_bytes,
            write_limit=self.write_limit,
            ping_interval=self.ping_interval,
            ping_timeout=self.ping_interval,
            close_timeout=self.close_timeout,
            ssl=self.ssl,
            create_connection=conn_class,
            backlog=ACCEPT_BATCH,
        )
        widen_queue(self._server.sockets)  # a burst waits in the kernel, not the loop
        self.port = int(self._server.sockets[0].getsockname()[1])

    def _netloc(self) -> str:
        """``host:port`` for a URL (an IPv6 host in brackets)."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{host}:{self.port}"

    async def start(self) -> None:
        raise NotImplementedError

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
        """Stop accepting and close every connection with 1001 (aborted after the close
        grace when the peer does not take the close)."""
        for conn in list(self._connections):
            conn.abort_after(CLOSE_GRACE + 0.5)
        if self.turnstile is not None:
            self.turnstile.close()
        server = self._server
        if server is not None:
            server.close(close_connections=True)
            try:
                await server.wait_closed()
            except asyncio.CancelledError:
                what = type(self).__name__
                _log.warning("%s: close cut short: %s", what, self._still_open(server))
                raise

    def _still_open(self, server: Server) -> str:
        """What a close that did not finish waits for (for the shutdown's log line)."""
        states: dict[str, int] = {}
        for conn in {*server.all_connections, *self._connections}:
            state = conn.protocol.state.name.lower()
            if conn.transport.is_closing():
                state += " (transport closing)"
            states[state] = states.get(state, 0) + 1
        busy = sum(1 for task in server.handler_tasks if not task.done())
        listed = ", ".join(f"{n} {state}" for state, n in sorted(states.items())) or "none"
        return f"connections: {listed}; handlers still running: {busy}"

    def accepted(self, conn: RelayConnection) -> None:
        """A new connection (from ``connection_made``): a slot among those that have not
        subscribed yet, or a 503 written before its request is even read."""
        self._connections.add(conn)
        conn.connection_lost_waiter.add_done_callback(lambda _f: self._connections.discard(conn))
        conn.take_hold(self.policy)

    def _refusal(
        self, conn: RelayConnection, exc: SubscriptionError | Refusal, who: tuple[str, str]
    ) -> Response:
        """The answer to a refused handshake, counted and logged (rate-limited) as the
        ``who`` of bad options and of any other refusal."""
        self.refused += 1
        peer = peer_address(conn)
        if isinstance(exc, SubscriptionError):
            self.policy.refuse("options")
            self.policy.log_refusal(who[0], peer, str(exc), "options")
            return response(*json_reply(400, exc.to_dict()))
        self.policy.log_refusal(who[1], peer, exc.reason, exc.kind)
        return response(*json_reply(exc.status, exc.as_dict()))
