"""The garbage collector in a daemon that must not pause the stream.

A full collection holds the event loop for as long as it takes to traverse every
object tracked since start: the modules, classes and functions imported, the
configuration, the ring. A relay that has just started tracks some 45,000 of them,
tens of milliseconds of traversal during which no frame is read or written.

Once the relay has started, :func:`settle` collects what start-up left and moves every
object alive then to the collector's permanent generation (``gc.freeze``), so later
collections traverse only what came after: the connections, their tasks and the frames
of the ring. Objects frozen are still freed by reference counting; only a cycle among
them would stay.

The other half is not to make cycles per connection at all (their objects are then
freed as the connection ends, not left to a full collection):
:func:`let_go`, :func:`untraced` and :func:`nothing` here, used by
``RelayConnection.connection_lost``, the TCP subscriber's,
``WebSocketSink.detach``, ``Group.touch``; ``tests/e2e/test_garbage.py`` checks every
way a connection can end.
"""

from __future__ import annotations

import asyncio
import gc
import time
from dataclasses import dataclass, field
from typing import Any


def settle() -> int:
    """Collect, then freeze every object alive now; how many are frozen. From then on
    every collection's pause is counted (:func:`watch`)."""
    gc.collect()
    gc.freeze()
    watch()
    return gc.get_freeze_count()


@dataclass
class Pauses:
    """The collections since :func:`watch`, per generation, and how long they held the
    thread that ran them (``/metrics``: ``relay_gc_*``)."""

    collections: list[int] = field(default_factory=lambda: [0, 0, 0])
    seconds: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    longest: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    _started: float = 0.0

    def __call__(self, phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            self._started = time.perf_counter()
            return
        g = int(info["generation"])
        took = time.perf_counter() - self._started
        self.collections[g] += 1
        self.seconds[g] += took
        self.longest[g] = max(self.longest[g], took)


PAUSES = Pauses()


def watch() -> Pauses:
    """Count every collection's pause from now on (once: later calls change nothing)."""
    if PAUSES not in gc.callbacks:
        gc.callbacks.append(PAUSES)
    return PAUSES


def let_go(transport: asyncio.BaseTransport | None) -> None:
    """Called from a protocol's ``connection_lost``: asyncio's selector transport keeps
    its read callback, a method of itself, after it has closed, a cycle that holds the
    transport, its socket object and buffers. The transport reads no more (its reader is
    gone), so the callback can go."""
    if transport is not None and "_read_ready_cb" in vars(transport):
        vars(transport)["_read_ready_cb"] = None


def untraced(*errors: BaseException | None) -> None:
    """Drop the tracebacks of ``errors`` and of the errors they were raised from (a
    traceback holds the frames it was raised through, and the object that keeps the
    error is often among their locals: a cycle). Their messages stay."""
    seen: set[int] = set()
    todo = [e for e in errors if e is not None]
    while todo:
        exc = todo.pop()
        if id(exc) in seen:
            continue
        seen.add(id(exc))
        exc.__traceback__ = None
        todo += [e for e in (exc.__cause__, exc.__context__) if e is not None]


def nothing() -> None:
    """A callback that does nothing: what a callback that referred back to its owner
    becomes once the owner is done."""
