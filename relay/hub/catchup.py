"""Catching up from the ring: prerolls and sequential subscribers that fell behind.

A catching-up subscriber walks the ring from its ``cursor``, each frame written while its
transport takes it, with ``dropped`` counting what the ring overwrote before it got there
(the gate counts of the frames, kept per ring slot in the *marks*, make the count exact).
At the ring's end it is live again (or skipping, when frames were lost on the way).

All of this shares one budget of time per frame published (``budget``, measured), so
that joiners with a long preroll and slow sequential subscribers never take a frame
interval from the live ones: a subscriber that finds the budget spent is *paced*, and
its publisher is asked to go on after the next frame.

After a frame only the first few paced subscribers go on (``RESUME_PER_FRAME``), in
the order they were first paced: the budget serves one or two of them anyway, and
waking every paced subscriber for every frame cost more than the budget itself (500
joiners with a long preroll: every frame woke 400 tasks that found the budget spent,
tens of milliseconds of the event loop per frame, taken from the live subscribers). So
joiners are served in the order they came, each to its end, not all a little each.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import time
from collections.abc import Callable

from relay.hub.gate import Gate
from relay.hub.state import CATCHING_UP, LIVE, SKIPPING, Subscriber, enter, leave
from relay.hub.stats import CatchUpStatistics
from relay.hub.variants import Variants
from relay.hub.writes import WritePath
from relay.model import SourceState
from relay.ring import Entry, Ring, matches_avatar

logger = logging.getLogger("relay.hub")

CATCH_UP_BUDGET = 0.002
"""Seconds of preroll and catch-up work per frame published (all subscribers together)."""
CATCH_UP_CAP = 0.01
"""The most catch-up time that can build up while nobody needs it."""
RESUME_PER_FRAME = 4
"""Paced subscribers that go on after each frame (the first ones paced)."""


class CatchUp:
    """Catch-up of every behind subscriber, within a budget per frame."""

    def __init__(
        self,
        ring: Ring,
        variants: Variants,
        writes: WritePath,
        now: Callable[[], float],
        state: Callable[[], SourceState],
        *,
        budget: float = CATCH_UP_BUDGET,
        perf: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.ring = ring
        self.variants = variants
        self.writes = writes
        self._now = now
        self._state = state
        self.budget = budget
        self._perf = perf
        self._left = CATCH_UP_CAP
        """Catch-up time left (seconds); refilled by every frame published."""
        self._paced: dict[int, Subscriber] = {}
        """Subscribers that stopped for the budget, waiting to go on."""
        self._queue: list[tuple[int, int]] = []
        """(order, subscriber id) of the paced ones, a heap: the first paced go on
        first (ids no longer in ``_paced`` are skipped when they come up)."""
        self._order: dict[int, int] = {}
        """subscriber id -> when it was first paced, kept until it is back live."""
        self._serial = itertools.count()
        self.paced = 0
        self._marks: dict[int, tuple[int, dict[int, int]]] = {}
        """ring slot -> (position, gate serial -> gate count if passed, else -1)."""

    def statistics(self) -> CatchUpStatistics:
        return CatchUpStatistics(
            budget_ms=1000.0 * self.budget, paced=self.paced, waiting=len(self._paced)
        )

    def marked(self, entry: Entry, marks: dict[int, int]) -> None:
        """What every gate decided for ``entry``, kept as long as its ring slot."""
        self._marks[entry.position % self.ring.max_frames] = (entry.position, marks)

    def _mark(self, entry: Entry, gate: Gate) -> int | None:
        """The gate count of ``entry`` if the gate passed it, -1 if it did not, None if
        the gate did not exist yet."""
        held = self._marks.get(entry.position % self.ring.max_frames)
        if held is None or held[0] != entry.position:
            return None
        return held[1].get(gate.serial)

    def published(self) -> None:
        """A frame was published: more budget, and the paced ones go on."""
        self._left = min(CATCH_UP_CAP, self._left + self.budget)
        self.variants.let_go_old(self.ring.first_position)
        resumed = 0
        queue = self._queue
        while queue and resumed < RESUME_PER_FRAME:
            rec = self._paced.pop(heapq.heappop(queue)[1], None)
            if rec is None:
                continue  # gone, or resumed another way
            rec.paced = False
            if rec.state is not CATCHING_UP:
                continue
            resumed += 1
            if rec.sink.catches_up:
                self.request(rec)
            else:
                self.catch_up(rec)

    def request(self, rec: Subscriber) -> None:
        """Ask ``rec``'s publisher to catch it up; a sink that leaves it to the hub is
        caught up by the write path after its group's next write."""
        if not rec.sink.catches_up:
            return
        try:
            rec.sink.request_catch_up()
        except Exception:
            logger.exception("subscriber %d: catch-up request failed", rec.id)

    def from_ring(self, rec: Subscriber, entry: Entry) -> None:
        """A sequential ``rec`` continues from ``entry`` in the ring."""
        rec.cursor = entry.position
        enter(rec, CATCHING_UP)
        self.request(rec)

    def forget(self, rec: Subscriber) -> None:
        self._paced.pop(rec.id, None)
        self._order.pop(rec.id, None)

    def _pace(self, rec: Subscriber) -> None:
        """``rec`` found the budget spent: it waits its turn (the place it first had)."""
        rec.paced = True
        self.paced += 1
        if rec.id in self._paced:
            return
        self._paced[rec.id] = rec
        order = self._order.setdefault(rec.id, next(self._serial))
        heapq.heappush(self._queue, (order, rec.id))

    def catch_up(self, rec: Subscriber, limit: int = 256) -> bool:
        """Write a behind subscriber's backlog from the ring while its transport takes it,
        at most ``limit`` frames; True once it is back on the live path (or gone)."""
        if rec.state is not CATCHING_UP:
            return True
        group = rec.group
        gate = group.gate
        ring = self.ring
        state_now = self._state().value
        written = 0
        # the budget pays for the whole walk (the ring, the gate marks, the render, the
        # write), not only the render and the write: for joiners of a shared contract
        # the renders are kept, and the rest of the walk is most of the cost
        mark = self._perf()
        while True:
            # What the ring overwrote is counted by the gate counts below.
            rec.cursor = max(rec.cursor, ring.first_position)
            if rec.cursor >= ring.next_position:
                self._caught_up(rec, gate)
                return True
            if written >= limit:
                return False
            if self._left <= 0.0:
                # the budget of this frame interval is spent: go on after a next frame
                self._pace(rec)
                return False
            entry = ring.get(rec.cursor)
            if entry is None:  # pragma: no cover - positions in range are held
                rec.cursor += 1
                continue
            cum = self._mark(entry, gate)
            if cum == -1 or (
                cum is None
                and not (rec.last_cum is None and matches_avatar(entry.frame, gate.avatar))
            ):
                # Not for this gate; or older than the gate and not a preroll frame.
                rec.cursor += 1
                continue
            try:
                writable = rec.can_write()
            except Exception:
                self.writes.broken(rec)
                return True
            if not writable:
                if rec.blocked_since is None:
                    rec.blocked_since = self._now()
                return False
            if not self._write(rec, entry, cum, state_now):
                return True  # its variant cannot be rendered: closed
            written += 1
            now = self._perf()
            self._left -= now - mark
            mark = now

    def _write(self, rec: Subscriber, entry: Entry, cum: int | None, state_now: str) -> bool:
        """Write ``entry`` to ``rec``; False when its variant could not be rendered."""
        last = rec.last_cum
        dropped = max(0, cum - last - 1) if (cum is not None and last is not None) else 0
        state = state_now if state_now != "live" else entry.state.value
        try:
            data = self.variants.framed(entry, rec.group, state, dropped)
        except Exception as exc:
            self.writes.render_failed(rec.group, exc)
            return False
        rec.write(data)
        if entry.position < self.ring.next_position - self.variants.cache_frames:
            self.variants.keep_old(entry)
        rec.sent_extra += 1
        rec.bytes_extra += len(data)
        self.writes.report_dropped(rec, dropped)
        self.writes.frames_sent += 1
        rec.last_t = entry.t
        rec.blocked_since = None
        if cum is not None:
            rec.last_cum = cum
        rec.cursor += 1
        return True

    def _caught_up(self, rec: Subscriber, gate: Gate) -> None:
        self._order.pop(rec.id, None)
        leave(rec)
        if rec.last_cum is not None and rec.last_cum < gate.cum:
            enter(rec, SKIPPING)  # the next frame reports what was lost
            return
        rec.blocked_since = None
        if rec.episodes:
            logger.info("subscriber %d caught up", rec.id)
        enter(rec, LIVE)
        rec.last_cum = gate.cum
