"""How long the daemon's event loop runs between two looks at its sockets.

Everything the relay does runs on one event loop; while it runs one stretch of
callbacks (a frame's writes, a burst of accepts and handshakes, a garbage collection
inside them) no socket is read, so a frame the source sent meanwhile waits in the
kernel. The relay's own ``t`` is stamped when the frame is read, so that wait shows in
no latency a subscriber can compute; it shows here: the time from each return of the
selector to its next call, in ``/metrics`` as ``relay_loop_busy_seconds`` (a histogram)
and ``relay_loop_busy_max_seconds``.

``relay serve`` runs on a loop made by :func:`new_loop`, whose selector is a
:class:`WatchedSelector`; a relay started in a program of its own (``Relay`` in tests,
an embedding application) reports nothing here unless that program does the same.
"""

from __future__ import annotations

import asyncio
import bisect
import selectors
import time
from dataclasses import dataclass, field

BUCKETS = (0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 1.0)
"""Upper bounds (seconds) of the histogram's buckets; a last one takes the rest."""


@dataclass
class Busy:
    """The loop's busy stretches since start (or the last :meth:`reset`)."""

    counts: list[int] = field(default_factory=lambda: [0] * (len(BUCKETS) + 1))
    """Stretches per bucket (not cumulative), the last over ``BUCKETS[-1]``."""
    total: float = 0.0
    longest: float = 0.0
    watched: bool = False
    """A :class:`WatchedSelector` reports here (else the figures mean nothing)."""
    _skip = False

    def record(self, seconds: float) -> None:
        if self._skip:
            self._skip = False
            return
        if seconds < BUCKETS[0]:
            self.counts[0] += 1  # most stretches: no search
        else:
            self.counts[bisect.bisect_left(BUCKETS, seconds)] += 1
        self.total += seconds
        self.longest = max(self.longest, seconds)

    def reset(self) -> None:
        """Start counting afresh; the stretch running now (start-up's) is left out."""
        self.counts = [0] * (len(BUCKETS) + 1)
        self.total = self.longest = 0.0
        self._skip = True

    def count(self) -> int:
        return sum(self.counts)

    def cumulative(self) -> list[tuple[str, int]]:
        """``(le, stretches <= le)`` for each bucket and ``+Inf``: Prometheus's form."""
        out: list[tuple[str, int]] = []
        running = 0
        for le, n in zip((*(repr(b) for b in BUCKETS), "+Inf"), self.counts, strict=True):
            running += n
            out.append((le, running))
        return out


BUSY = Busy()


class WatchedSelector(selectors.DefaultSelector):
    """The platform's selector, timing what the loop does between two of its calls."""

    def __init__(self, busy: Busy = BUSY) -> None:
        super().__init__()
        self.busy = busy
        busy.watched = True
        self._back: float | None = None

    def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
        now = time.perf_counter()
        if self._back is not None:
            self.busy.record(now - self._back)
        try:
            return super().select(timeout)
        finally:
            self._back = time.perf_counter()


def new_loop() -> asyncio.AbstractEventLoop:
    """An event loop whose busy stretches are counted in :data:`BUSY` (``loop_factory``
    of ``asyncio.Runner``)."""
    return asyncio.SelectorEventLoop(WatchedSelector())
