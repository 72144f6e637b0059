"""Events the decoders hand back (calc-stream.md sections 2 and 5)."""

from __future__ import annotations

from dataclasses import dataclass

from relay.model import Frame


@dataclass(frozen=True, slots=True)
class FrameReceived:
    """A valid frame and the exact bytes it was decoded from."""

    frame: Frame
    raw: bytes


@dataclass(frozen=True, slots=True)
class BytesDiscarded:
    """A run of bytes that held no valid frame: one event per bad run."""

    count: int
    reason: str


@dataclass(frozen=True, slots=True)
class HeaderReceived:
    """A string stream's channel-header line (``01-X-x 01-X-y ...``)."""

    columns: tuple[str, ...]


Event = FrameReceived | BytesDiscarded | HeaderReceived


class DiscardRuns:
    """The decoders' bookkeeping of discarded bytes (binary and string alike).

    Consecutive discards join one run, reported as one :class:`BytesDiscarded` under the
    reason of the run's first bytes when the run ends (a frame follows, or the stream
    ends); a run longer than ``max_run`` bytes is reported in pieces of ``max_run``, so
    that endless garbage still shows up while it lasts. Counted by reason, in runs and in
    bytes. A decoder calls :meth:`_init_discards` in its constructor and appends to
    ``_events`` itself.
    """

    _events: list[Event]
    _max_run: int
    _pending_count: int
    _pending_reason: str
    _runs: dict[str, int]
    _discarded: dict[str, int]

    def _init_discards(self, reasons: tuple[str, ...], max_run: int) -> None:
        self._events = []
        self._max_run = max_run
        self._pending_count = 0
        self._pending_reason = ""
        self._runs = dict.fromkeys(reasons, 0)
        self._discarded = dict.fromkeys(reasons, 0)

    def _discard(self, count: int, reason: str) -> None:
        if count <= 0:
            return
        if self._pending_count == 0:
            self._pending_reason = reason
        self._pending_count += count
        while self._pending_count >= self._max_run:
            self._emit_discard(self._max_run)
            self._pending_count -= self._max_run

    def _emit_discard(self, count: int) -> None:
        reason = self._pending_reason
        self._events.append(BytesDiscarded(count, reason))
        self._runs[reason] += 1
        self._discarded[reason] += count

    def _flush_pending(self) -> None:
        if self._pending_count:
            self._emit_discard(self._pending_count)
            self._pending_count = 0

    def _discard_stats(self) -> dict[str, object]:
        return {
            "discarded_runs": {r: n for r, n in self._runs.items() if n},
            "discarded_bytes": {r: n for r, n in self._discarded.items() if n},
            "discarded_runs_total": sum(self._runs.values()),
            "discarded_bytes_total": sum(self._discarded.values()),
            "pending_discard_bytes": self._pending_count,
        }
