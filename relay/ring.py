"""The ring of recent frames (architecture.md, "Fan-out").

Bounded by a number of frames and, optionally, by an age in seconds (measured between
the newest and the oldest entry's arrival times, so the ring never reads a clock). Each
entry has a ring *position* (one counter for the whole ring, so a subscriber's cursor is
one integer) and a *seq* per avatar (subscriber-api.md 2.2: gap-free at the source; a
relaying source may give its own). Every entry carries a small :class:`RenderCache`: the
frame converted per contract, the payload per variant, the framed bytes per transport;
the hub clears it once the entry is older than its cache window, and it dies with the
entry at the latest, so memory stays bounded by the ring.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

from relay.coords import Converted
from relay.framing import Payload
from relay.model import Frame, SourceState, Wire


class RenderCache:
    """What the hub made of one entry, by the ids the hub gives contracts and variants
    (never reused, so a stale key never matches)."""

    __slots__ = ("converted", "framed", "kept", "kept_bytes", "kept_renders", "payloads")

    def __init__(self) -> None:
        self.converted: dict[int, Converted] = {}
        """contract id -> the frame in that contract"""
        self.payloads: dict[tuple[int, str], Payload] = {}
        """(variant id, source state) -> the frame message"""
        self.framed: dict[tuple[int, str, str], bytes] = {}
        """(variant id, framing key, source state) -> bytes ready to write"""
        self.kept = False
        """Rendered again for a catch-up after its window (the hub keeps a few)."""
        self.kept_bytes = 0
        """What its renders held when the hub last counted them (while ``kept``)."""
        self.kept_renders = 0
        """How many renders it held then (:meth:`renders`)."""

    def clear(self) -> None:
        self.converted.clear()
        self.payloads.clear()
        self.framed.clear()
        self.kept = False
        self.kept_bytes = 0
        self.kept_renders = 0

    def renders(self) -> int:
        """How many renders it holds: when that has not changed, neither has its size."""
        return len(self.converted) + len(self.payloads) + len(self.framed)

    def size(self) -> int:
        """Bytes held by the renders (the converted arrays, payloads, framed bytes; a
        framing that adds nothing keeps the payload's own bytes, counted once)."""
        arrays = sum(
            c.data.nbytes + (0 if c.euler is None else c.euler.nbytes)
            for c in self.converted.values()
        )
        payloads = {id(p.data): len(p.data) for p in self.payloads.values()}
        framed = {id(b): len(b) for b in self.framed.values()}
        return arrays + sum((payloads | framed).values())


@dataclass(slots=True, eq=False)
class Entry:
    """One received frame as the hub keeps it."""

    position: int
    seq: int
    frame: Frame
    raw: bytes
    wire: Wire
    t: float
    """Arrival time (Unix seconds), stamped by the source."""
    state: SourceState
    """The source's state when the frame arrived."""
    cache: RenderCache = field(default_factory=RenderCache)


class Ring:
    """A bounded sequence of entries addressed by position."""

    def __init__(self, max_frames: int = 1024, max_seconds: float | None = None) -> None:
        if max_frames < 1:
            raise ValueError("max_frames must be at least 1")
        if max_seconds is not None and max_seconds <= 0:
            raise ValueError("max_seconds must be above 0")
        self.max_frames = max_frames
        self.max_seconds = max_seconds
        self._slots: list[Entry | None] = [None] * max_frames
        self._first = 0
        """Position of the oldest entry held."""
        self._next = 0
        """Position the next entry gets."""
        self._next_seq: dict[int, int] = {}
        self.overwritten = 0
        """Entries pushed out (by size or age) since the start."""

    def append(
        self,
        frame: Frame,
        raw: bytes,
        wire: Wire,
        t: float,
        *,
        state: SourceState = SourceState.LIVE,
        seq: int | None = None,
    ) -> Entry:
        """Add a frame; its seq is the avatar's next one unless ``seq`` is given."""
        avatar = frame.avatar
        if seq is None:
            seq = self._next_seq.get(avatar, 0)
        self._next_seq[avatar] = seq + 1
        pos = self._next
        entry = Entry(pos, seq, frame, raw, wire, t, state)
        cap = self.max_frames
        if pos - self._first >= cap:
            self._first += 1
            self.overwritten += 1
        self._slots[pos % cap] = entry
        self._next = pos + 1
        if self.max_seconds is not None:
            horizon = t - self.max_seconds
            while self._first < pos:
                oldest = self._slots[self._first % cap]
                if oldest is None or oldest.t >= horizon:
                    break
                self._slots[self._first % cap] = None
                self._first += 1
                self.overwritten += 1
        return entry

    @property
    def first_position(self) -> int:
        """Position of the oldest entry held (== next_position when empty)."""
        return self._first

    @property
    def next_position(self) -> int:
        """Position the next appended entry will get."""
        return self._next

    def __len__(self) -> int:
        return self._next - self._first

    def get(self, position: int) -> Entry | None:
        """The entry at ``position``, or None if it was overwritten or is not there yet."""
        if self._first <= position < self._next:
            return self._slots[position % self.max_frames]
        return None

    def latest(self) -> Entry | None:
        return self.get(self._next - 1)

    def since(self, position: int) -> Iterator[Entry]:
        """Entries from ``position`` (or the oldest held) to the newest, in order."""
        for pos in range(max(position, self._first), self._next):
            entry = self._slots[pos % self.max_frames]
            if entry is not None:
                yield entry

    def recent(self, count: int, avatar: int | str | None = None) -> list[Entry]:
        """The last ``count`` entries (of one avatar, by index or name), oldest first."""
        out: list[Entry] = []
        pos = self._next - 1
        while pos >= self._first and len(out) < count:
            entry = self._slots[pos % self.max_frames]
            if entry is not None and matches_avatar(entry.frame, avatar):
                out.append(entry)
            pos -= 1
        out.reverse()
        return out

    def statistics(self) -> RingStatistics:
        oldest = self.get(self._first)
        newest = self.latest()
        return RingStatistics(
            frames=len(self),
            max_frames=self.max_frames,
            max_seconds=self.max_seconds,
            overwritten=self.overwritten,
            first_position=self._first,
            next_position=self._next,
            span_s=(newest.t - oldest.t) if oldest and newest else 0.0,
        )


@dataclass(frozen=True, slots=True)
class RingStatistics:
    """A snapshot of the ring (``/api/status`` ``ring``)."""

    frames: int
    max_frames: int
    max_seconds: float | None
    overwritten: int
    first_position: int
    next_position: int
    span_s: float


def matches_avatar(frame: Frame, avatar: int | str | None) -> bool:
    """Whether ``frame`` belongs to the avatar filter (None: every avatar)."""
    if avatar is None:
        return True
    if isinstance(avatar, int):
        return frame.avatar == avatar
    return frame.name == avatar
