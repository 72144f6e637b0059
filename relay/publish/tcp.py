"""TCP publishing (subscriber-api.md section 3): fixed-profile and negotiated listeners.

- **fixed profile** (``options`` given): every client gets the configured stream as soon
  as it connects, no handshake and no hello. With ``format=binary`` the listener is a
  drop-in Axis Neuron Calc port: the bytes are the source's frames, back to back,
  byte-identical; with ``format=bvh`` a drop-in BVH port. Every fixed profile of a frame
  format (binary, text, bvh, bvh-text) is a drop-in port (:mod:`relay.publish.dropin`):
  one send per frame, never joined, and a frame that the socket cannot take whole is
  dropped whole, because its readers take each ``recv()`` as one frame.
- **negotiated** (``options=None``): the client's first line, within
  ``policy.hello_timeout`` and at most ``policy.max_hello_bytes`` long, holds the options
  as a query string or a JSON object; the relay answers with the hello object as one
  JSON line, then the stream. A bad line gets one JSON error line naming the option,
  then the connection closes.

Framing (``framing.TcpFraming``): json one object per line, msgpack consecutive objects,
binary and text the Axis Neuron frames back to back. Status messages are sent where the
format has room for them (json, msgpack).

A negotiated connection holds a slot among the connections that have not subscribed yet
until its line comes (``AccessPolicy.hold``), then a subscribed connection's slot; every
slot and reservation is given back in ``connection_lost``, the one path every connection
takes out. A close that cannot complete because the peer reads nothing (an error line, a
shutdown) ends in an abort after ``CLOSE_GRACE`` seconds.

Each connection is an ``asyncio.Protocol``: the hub writes the shared framed bytes to its
transport on the live path; flow control (``pause_writing``/``resume_writing``, bound
``write_limit``) is what ``can_write()`` reports, and ``resume_writing`` is where a
``sequential`` subscriber that fell behind is caught up from the ring. Nothing waits on a
subscriber; the stall watchdog aborts a connection stuck past its bound.
"""

from __future__ import annotations

import asyncio
import logging
import socket
import ssl as ssl_module
from collections.abc import Mapping

import orjson

from relay import messages
from relay.errors import Refusal, SubscriptionError
from relay.framing import TCP, Framing
from relay.gcpolicy import let_go
from relay.hub import CLOSE_TOO_SLOW, Hub, Reservation, Subscriber
from relay.jsonbound import loads_bounded
from relay.publish.dropin import DROPIN, KernelQueue
from relay.publish.sinks import TransportSink
from relay.publish.turnstile import ACCEPT_BATCH, widen_queue
from relay.readinto import ReadInto
from relay.security import AccessPolicy, Hold, Ticket
from relay.subscription import Subscription

logger = logging.getLogger(__name__)

DEFAULT_WRITE_LIMIT = 256 * 1024
CLOSE_GRACE = 1.0
"""Seconds a closing connection may take to flush (an error line, the last frames)
before it is aborted: a peer that reads nothing would otherwise keep it forever."""


def _error_line(message: Mapping[str, object]) -> bytes:
    return orjson.dumps(message) + b"\n"


def set_send_buffer(transport: asyncio.BaseTransport, size: int | None) -> None:
    """Bound the kernel's send buffer of a client socket (None: leave autotuning on)."""
    if size is None:
        return
    sock = transport.get_extra_info("socket")
    if sock is not None:
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, size)
        except OSError:  # pragma: no cover - not a socket we can tune
            logger.debug("could not set SO_SNDBUF", exc_info=True)


class _TcpSubscriber(ReadInto, TransportSink):
    """One TCP client: the hub's sink for it, and its handshake when negotiated."""

    framing: Framing = TCP

    def __init__(self, listener: TcpPublisher) -> None:
        self.listener = listener
        self.hub = listener.hub
        self.transport: asyncio.Transport | None = None
        self.peer = ""
        self.hold: Hold | None = None
        self.ticket: Ticket | None = None
        self.reservation: Reservation | None = None
        self.handle: Subscriber | None = None
        self._writable = False
        self._buffer = bytearray()
        self._timer: asyncio.TimerHandle | None = None
        self._again: asyncio.Handle | None = None
        self._abort: asyncio.TimerHandle | None = None
        self._refused = False
        self.kernel: KernelQueue | None = None
        """A drop-in port's view of the socket (None: an ordinary subscriber)."""
        self._frame_len = 1
        self._hello_limit = listener.policy.max_hello_bytes
        """The policy's bound as this connection came (a reload applies to later ones)."""
        self._detached()

    # -- the hub's sink ------------------------------------------------------------------

    def can_write(self) -> bool:
        """Connected, not closing, and the transport's buffer under its bound (the
        flow-control callbacks keep ``_writable``); on a drop-in port, the transport's
        buffer empty and the socket able to take a whole frame now."""
        if self.kernel is None:
            return self._writable and not self._closing()
        transport = self.transport
        return (
            self._writable
            and transport is not None
            and not transport.is_closing()
            and transport.get_write_buffer_size() == 0
            and self.kernel.fits(self._frame_len)
        )

    def _write_frame(self, data: bytes) -> None:
        """A drop-in port's frame: one send of the whole frame (``can_write`` said it fits)."""
        self._frame_len = len(data)
        transport = self.transport
        if transport is not None and not transport.is_closing():
            transport.write(data)

    def write(self, data: bytes) -> None:
        self._not_direct()
        transport = self.transport
        if transport is not None and not transport.is_closing():
            transport.write(data)

    def is_gone(self) -> bool:
        return self.transport is None or self.transport.is_closing()

    def close(self, code: int, reason: str) -> None:
        transport = self.transport
        if transport is None:
            return
        self._writable = False
        self._not_direct()
        if code == CLOSE_TOO_SLOW:
            logger.info("TCP subscriber %s aborted: %s", self.peer, reason)
            transport.abort()
        else:
            self._close_soon(transport)

    def _close_soon(self, transport: asyncio.Transport) -> None:
        """Close after what is buffered is sent, or abort after the grace."""
        transport.close()
        if self._abort is None:
            self._abort = asyncio.get_running_loop().call_later(CLOSE_GRACE, transport.abort)

    def request_catch_up(self) -> None:
        """Catch up soon (the hub calls this when a subscriber falls behind, joins with a
        preroll, or may go on after its catch-up budget); ``resume_writing`` also does
        when the transport drains."""
        if self._again is None and self._writable:
            self._again = asyncio.get_running_loop().call_soon(self._catch_up)

    # -- asyncio.Protocol ----------------------------------------------------------------

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        self._attach(transport)
        listener = self.listener
        sock = transport.get_extra_info("socket")
        if listener.dropin and sock is not None and transport.get_extra_info("sslcontext") is None:
            # a drop-in port: whole frames or none, one send each (relay.publish.dropin)
            self.framing = DROPIN
            self.kernel = KernelQueue(sock)
            self.direct_path = None
            self.write_unchecked = self._write_frame
        peername = transport.get_extra_info("peername")
        self.peer = ":".join(str(p) for p in peername[:2]) if peername else "?"
        limit = listener.write_limit
        transport.set_write_buffer_limits(high=limit, low=limit // 2)
        set_send_buffer(transport, listener.send_buffer)
        address = str(peername[0]) if peername else ""
        listener.clients.add(self)
        if listener.subscription is not None:
            self._start(listener.subscription, hello=False, address=address)
            return
        try:
            self.hold = listener.policy.hold(address, transport.abort)
        except Refusal as exc:
            self._refuse(exc.as_dict(), exc.reason, exc.kind)
        else:
            self._timer = asyncio.get_running_loop().call_later(
                listener.policy.hello_timeout, self._hello_timed_out
            )

    def data_received(self, data: bytes) -> None:
        if self.handle is not None or self.listener.subscription is not None:
            return  # clients have nothing more to say: discarded, never buffered
        if self._refused or self.transport is None or self.transport.is_closing():
            return
        self._buffer += data
        end = self._buffer.find(b"\n")
        limit = self._hello_limit
        if (end < 0 and len(self._buffer) > limit) or end > limit:
            self._buffer.clear()
            self._count_refusal("hello_size")
            message = f"the options line is longer than {limit} bytes"
            self._refuse(messages.error(message, option="hello"), message)
            return
        if end < 0:
            return
        line = bytes(self._buffer[:end]).strip()
        self._buffer.clear()
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        self._negotiate(line)

    def pause_writing(self) -> None:
        self._writable = False
        self._not_direct()

    def resume_writing(self) -> None:
        self._writable = self.handle is not None
        self._not_direct()
        self._catch_up()

    def eof_received(self) -> bool | None:
        if self._refused and self.transport is not None:
            self.transport.close()  # the client read its line and left
        return None

    def connection_lost(self, exc: Exception | None) -> None:
        self._writable = False
        self._not_direct()
        for handle in (self._timer, self._again, self._abort):
            if handle is not None:
                handle.cancel()
        if self.handle is not None:
            self.hub.unsubscribe(self.handle)
            self.handle = None
            self.listener.connections -= 1
        for slot in (self.hold, self.ticket, self.reservation):
            if slot is not None:
                slot.release()
        self.hold = self.ticket = self.reservation = None
        self.listener.clients.discard(self)
        let_go(self.transport)
        self.transport = None
        self._detached()  # its direct path held ``can_write``: a cycle

    # -- handshake -----------------------------------------------------------------------

    def _negotiate(self, line: bytes) -> None:
        try:
            options: str | Mapping[str, object]
            if line.startswith(b"{"):
                try:
                    parsed = loads_bounded(line)
                except ValueError as exc:  # malformed, or nested too deep
                    raise SubscriptionError(
                        "hello",
                        line[:80].decode("utf-8", "replace"),
                        f"a query string or a JSON object ({exc})",
                    ) from None
                if not isinstance(parsed, dict):
                    raise SubscriptionError("hello", "", "a query string or a JSON object")
                options = parsed
            else:
                options = line.decode("utf-8")
            sub = self.hub.parse(options, "tcp")
        except UnicodeDecodeError:
            self._count_refusal("options")
            self._refuse(messages.error("not UTF-8", option="hello"), "not UTF-8")
            return
        except SubscriptionError as exc:
            self._count_refusal("options")
            self._refuse(exc.to_dict(), str(exc), "options")
            return
        self._start(sub, hello=True)

    def _start(self, sub: Subscription, *, hello: bool, address: str = "") -> None:
        policy = self.listener.policy
        try:
            policy.check_token(sub.token)
            reservation = self.hub.reserve(sub)
            try:
                hold = self.hold
                self.ticket = hold.admit() if hold is not None else policy.admit(address)
            except Refusal:
                reservation.release()
                raise
        except Refusal as exc:
            self._refuse(exc.as_dict(), exc.reason, exc.kind)
            return
        self.hold = None
        self.reservation = reservation
        if hello:
            self.write(
                orjson.dumps(self.hub.hello(sub), option=orjson.OPT_SERIALIZE_NUMPY) + b"\n"
            )
        self._writable = True
        self.listener.connections += 1
        self.handle = self.hub.subscribe(sub, self, reservation=reservation)

    def _hello_timed_out(self) -> None:
        self._timer = None
        self._count_refusal("hello_timeout")
        timeout = self.listener.policy.hello_timeout
        message = f"no options line within {timeout:g} s"
        self._refuse(messages.error(message, option="hello"), message)

    def _count_refusal(self, kind: str) -> None:
        self.listener.policy.refuse(kind)

    def _refuse(self, message: Mapping[str, object], reason: str, kind: str = "") -> None:
        """One JSON error line, then close (after the line is flushed, or abort after
        the grace); logged at most a few times per window."""
        self.listener.refused += 1
        self.listener.policy.log_refusal("TCP subscriber", self.peer, reason, kind)
        transport = self.transport
        if transport is None or transport.is_closing():
            return
        self._not_direct()
        self._refused = True
        transport.write(_error_line(message))
        if transport.can_write_eof():
            # a lingering close: the line and a FIN go out, and what the client is still
            # sending is read and dropped, so that its socket is not reset (which would
            # throw the line away) before it reads the line; aborted after the grace
            try:
                transport.write_eof()
            except OSError:  # the peer is gone already
                transport.abort()
                return
            self._abort = asyncio.get_running_loop().call_later(CLOSE_GRACE, transport.abort)
        else:
            self._close_soon(transport)

    # -- sequential catch-up -------------------------------------------------------------

    def _catch_up(self) -> None:
        self._again = None
        handle = self.handle
        if handle is None or handle.state != "catching-up" or not self._writable:
            return
        if not self.hub.catch_up(handle) and self._writable and not handle.paced:
            # the batch limit, not the transport, stopped it: go on after other work
            self._again = asyncio.get_running_loop().call_soon(self._catch_up)


class TcpPublisher:
    """One TCP listener: fixed profile (``options`` given) or negotiated (None)."""

    def __init__(
        self,
        hub: Hub,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        options: str | Mapping[str, object] | None = None,
        policy: AccessPolicy | None = None,
        ssl: ssl_module.SSLContext | None = None,
        write_limit: int = DEFAULT_WRITE_LIMIT,
        send_buffer: int | None = None,
    ) -> None:
        """Raises SubscriptionError when a fixed profile's ``options`` are bad.

        ``write_limit``: bytes a client's transport may hold before it misses frames;
        ``send_buffer``: SO_SNDBUF for each client socket (None: the kernel's autotuning,
        which on Linux lets a slow client hold up to ``tcp_wmem`` max, 4 MiB, of frames
        before the relay sees any back-pressure)."""
        self.hub = hub
        self.host = host
        self.port = port
        self.policy = policy or AccessPolicy()
        self.ssl = ssl
        self.write_limit = write_limit
        self.send_buffer = send_buffer
        self.options = options
        self.subscription: Subscription | None = (
            hub.parse(options, "tcp") if options is not None else None
        )
        self.dropin = self.subscription is not None and self.subscription.format in (
            "binary",
            "text",
            "bvh",
            "bvh-text",
        )
        """A drop-in Axis Neuron port (relay.publish.dropin)."""
        self._server: asyncio.Server | None = None
        self.clients: set[_TcpSubscriber] = set()
        self.connections = 0
        self.refused = 0

    @property
    def hello_limit(self) -> int:
        """The longest options line a new connection may send (the policy's, reloaded)."""
        return self.policy.max_hello_bytes

    @property
    def kind(self) -> str:
        return "fixed" if self.subscription is not None else "negotiated"

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        scheme = "tcps" if self.ssl is not None else "tcp"  # as relay tap reads it
        url = f"{scheme}://{host}:{self.port}"
        if isinstance(self.options, str) and self.options:
            url += "?" + self.options.lstrip("?")
        return url

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._server = await loop.create_server(
            lambda: _TcpSubscriber(self), self.host, self.port, ssl=self.ssl, backlog=ACCEPT_BATCH
        )
        widen_queue(self._server.sockets)  # a burst waits in the kernel, not the loop
        self.port = int(self._server.sockets[0].getsockname()[1])
        logger.info("TCP %s listener on %s", self.kind, self.url)

    async def serve_forever(self) -> None:
        if self._server is None:
            await self.start()
        assert self._server is not None
        try:
            if self._server.sockets:  # not closed by a shutdown before this task ran
                await self._server.serve_forever()
        finally:
            await self.close()

    def stop_accepting(self) -> None:
        """Close the listening socket; clients already connected keep their streams."""
        if self._server is not None:
            self._server.close()

    async def close(self) -> None:
        """Stop accepting and close every client (after what is buffered is sent)."""
        server = self._server
        if server is not None:
            server.close()
        for client in list(self.clients):
            client.close(1001, "relay shutting down")
        if server is not None:
            await server.wait_closed()

    def statistics(self) -> dict[str, object]:
        return {
            "url": self.url,
            "kind": self.kind,
            "dropin": self.dropin,
            "connections": self.connections,
            "refused": self.refused,
            "frames_not_fitting": sum(c.kernel.refused for c in self.clients if c.kernel),
        }
