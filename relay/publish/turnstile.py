"""Connections and handshakes a few at a time, so that a burst never holds the event loop.

A WebSocket handshake costs the relay about a millisecond of its one thread: the
request's checks, the response, the subscriber's hello and its first frames. Fifty
clients connecting in the same instant (a show's dashboards reconnecting after a
network blip, or an attacker) were handled in one pass of the event loop, 40 to 60 ms
in which the source was not read: the live subscribers then got the frames of that
time together, and all but the newest were superseded.

A :class:`Turnstile` lets ``per_turn`` callers through, then the rest wait for the next
turn, ``interval`` seconds later, in the order they came. Between turns the event loop
reads the source and writes its frames. The throughput stays far above any honest
need (``per_turn / interval`` handshakes a second).

Accepting is bounded the same way: asyncio accepts up to a server's ``backlog`` of
connections in one pass (and a flood of vanishing ones then costs a pass of tens of
milliseconds), and it also makes ``backlog`` the kernel's queue of connections waiting
to be accepted. The relay's servers are created with ``ACCEPT_BATCH`` and
:func:`widen_queue` then gives the kernel's queue ``LISTEN_QUEUE`` again, so a burst
waits in the kernel, not in the event loop, and no connection is turned away for it.
"""

from __future__ import annotations

import asyncio
import socket
from collections import deque
from collections.abc import Iterable

PER_TURN = 4
"""Handshakes that go on together."""
INTERVAL = 0.002
"""Seconds between turns while handshakes wait."""
ACCEPT_BATCH = 8
"""Connections a server accepts in one pass of the event loop (its asyncio ``backlog``)."""
LISTEN_QUEUE = 1024
"""Connections the kernel holds for a listener until they are accepted."""


def widen_queue(sockets: Iterable[socket.socket]) -> None:
    """Give each listening socket the kernel queue ``LISTEN_QUEUE`` (asyncio listened
    with the server's ``backlog``, ``ACCEPT_BATCH``): ``listen`` again on a duplicate of
    the socket, which changes the queue of the socket itself."""
    for sock in sockets:
        with socket.fromfd(sock.fileno(), sock.family, sock.type) as dup:
            dup.listen(LISTEN_QUEUE)


class Turnstile:
    """At most ``per_turn`` callers of :meth:`wait` go on per turn of ``interval``."""

    def __init__(self, per_turn: int = PER_TURN, interval: float = INTERVAL) -> None:
        if per_turn < 1 or interval <= 0:
            got = f"{per_turn}, {interval}"
            raise ValueError(f"turnstile: need per_turn >= 1 and interval > 0, got {got}")
        self.per_turn = per_turn
        self.interval = interval
        self._passed = 0
        """Callers let through in this turn."""
        self._waiting: deque[asyncio.Future[None]] = deque()
        self._timer: asyncio.TimerHandle | None = None
        self.waited = 0
        """Callers that had to wait for a later turn (counted since start)."""

    @property
    def queued(self) -> int:
        """Callers waiting now."""
        return len(self._waiting)

    async def wait(self) -> None:
        """Return at once while this turn has room; otherwise at a later turn, in order."""
        loop = asyncio.get_running_loop()
        if self._timer is None:
            self._passed = 0  # no turn running: this caller starts one
            self._timer = loop.call_later(self.interval, self._turn)
        if self._passed < self.per_turn and not self._waiting:
            self._passed += 1
            return
        future: asyncio.Future[None] = loop.create_future()
        self._waiting.append(future)
        self.waited += 1
        try:
            await future
        except asyncio.CancelledError:
            if future.done() and not future.cancelled():
                self._passed -= 1  # let through, but its caller is gone: give the room back
            raise

    def _turn(self) -> None:
        self._passed = 0
        waiting = self._waiting
        while waiting and self._passed < self.per_turn:
            future = waiting.popleft()
            if not future.done():  # a caller that gave up takes no room
                future.set_result(None)
                self._passed += 1
        if waiting or self._passed:
            self._timer = asyncio.get_running_loop().call_later(self.interval, self._turn)
        else:
            self._timer = None

    def close(self) -> None:
        """Stop the turns (the server is closing): whoever waits goes on now."""
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        while self._waiting:
            future = self._waiting.popleft()
            if not future.done():
                future.set_result(None)
