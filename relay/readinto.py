"""Reading sockets into one buffer per thread instead of a fresh 256 KiB one per read.

asyncio's selector transport reads a plain ``Protocol``'s socket with
``sock.recv(256 * 1024)``: every read allocates 256 KiB, receives a few bytes into it
and shrinks it. On glibc that allocation is either a ``mmap``/``mremap``/``munmap`` per
read (below the allocator's mmap threshold) or, once the threshold has risen past
256 KiB (it rises when a large block is freed), a carve from the heap whose shrunk
remainder pins the heap where it lands. The relay reads every subscriber's pongs and
every frame of its source this way; at 1,000 subscribers the second regime grew the
heap's free space by 2.2 -> 9.5 MB over 270 s while the bytes in use stayed at 24.0 MB
(``mallinfo2``), and the first cost ~500 system calls a second.

A protocol that is also an ``asyncio.BufferedProtocol`` is read with ``recv_into``
into the buffer it offers. :class:`ReadInto` offers one buffer per thread (an event
loop runs in one thread, and each read is handed on before the next) and passes the
bytes received, copied to their own exact size, to the protocol's ``data_received``,
so the protocol's code stays as it is. The UDP source reads datagrams into the same
buffer with ``recvfrom_into`` (``relay.sources.udp``): asyncio's datagram transport
allocates 256 KiB per datagram the same way, and has no buffered variant.
"""

from __future__ import annotations

import asyncio
import threading

READ_SIZE = 256 * 1024
"""Bytes one read may take: asyncio's own ``max_size`` for socket transports."""

_local = threading.local()


def read_buffer() -> memoryview:
    """This thread's read buffer (``READ_SIZE`` bytes): valid until the next read."""
    view: memoryview | None = getattr(_local, "view", None)
    if view is None:
        view = _local.view = memoryview(bytearray(READ_SIZE))
    return view


class ReadInto(asyncio.Protocol, asyncio.BufferedProtocol):
    """Mix in after a protocol class: ``class P(SomeProtocol, ReadInto)``.

    The protocol keeps its ``data_received``; the transport reads into the thread's
    buffer and this calls it with the bytes received. Behind TLS the SSL layer reads the
    same way and the protocol sees the same calls."""

    def get_buffer(self, sizehint: int) -> memoryview:
        return read_buffer()

    def buffer_updated(self, nbytes: int) -> None:
        self.data_received(read_buffer()[:nbytes].tobytes())
