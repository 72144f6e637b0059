"""Subscribers, their groups, and every change of a subscriber's state, in one place.

A *group* is the subscribers that receive the same bytes: one variant (format,
contract, bones, fields), one framing (WebSocket, TCP, raw), one gate (avatar, rate).
Within its group a subscriber is in exactly one list, the one of its state:

==============  ===========  ==========================================================
state           list         what it means
==============  ===========  ==========================================================
``new``         none         just made; becomes live, or catching-up with a preroll
``live``        ``clean``    up to date: written every frame by the group's write path
``skipping``    ``dirty``    a ``latest`` subscriber that missed frames: retried on the
                             next frame with ``dropped`` in its message
``catching-up`` ``behind``   a ``sequential`` subscriber (or a preroll) walking the ring
                             from its ``cursor``
``closed``      none         gone; nothing is written to it again
==============  ===========  ==========================================================

The transitions below are the only ones (:func:`enter` refuses any other, a bug):

- new -> live (subscribed), new -> catching-up (a preroll);
- live -> skipping (``latest``, its transport over its bound), live -> catching-up
  (``sequential``, the same; or frames shed while it was up to date);
- skipping -> live (a frame written to it again);
- catching-up -> live (at the ring's end, nothing lost), catching-up -> skipping (at the
  end with frames lost on the way: the next frame says how many; or a ``latest``
  preroll that could not be written);
- any -> closed.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import TYPE_CHECKING

from relay.framing import Framing
from relay.hub.gate import Gate
from relay.ring import Entry
from relay.subscription import Subscription, Variant

if TYPE_CHECKING:
    from relay.fanout import DirectPath, DirectPlan
    from relay.hub.sink import SubscriberSink


class SubscriberState(StrEnum):
    NEW = "new"
    LIVE = "live"
    SKIPPING = "skipping"
    CATCHING_UP = "catching-up"
    CLOSED = "closed"


NEW = SubscriberState.NEW
LIVE = SubscriberState.LIVE
SKIPPING = SubscriberState.SKIPPING
CATCHING_UP = SubscriberState.CATCHING_UP
CLOSED = SubscriberState.CLOSED

_ALLOWED: dict[SubscriberState, frozenset[SubscriberState]] = {
    NEW: frozenset((LIVE, CATCHING_UP, CLOSED)),
    LIVE: frozenset((SKIPPING, CATCHING_UP, CLOSED)),
    SKIPPING: frozenset((LIVE, CLOSED)),
    CATCHING_UP: frozenset((LIVE, SKIPPING, CLOSED)),
    CLOSED: frozenset(),
}


class TransitionError(RuntimeError):
    """A state change the table does not allow: a bug in the relay."""


@dataclass(eq=False, slots=True)
class Subscriber:
    """One subscriber: the handle :meth:`Hub.subscribe` returns."""

    id: int
    subscription: Subscription
    sink: SubscriberSink
    group: Group
    since: float
    peer: str
    write: Callable[[bytes], None] = field(repr=False)
    """The sink's frame write (``write_unchecked``), looked up once."""
    can_write: Callable[[], bool] = field(repr=False)
    direct: DirectPath | None = field(repr=False, default=None)
    """The sink's socket for the C fan-out (:mod:`relay.fanout`), None for Python writes."""
    state: SubscriberState = NEW
    last_cum: int | None = None
    """The gate count of the last frame delivered (None: not known yet)."""
    cursor: int = 0
    """Catching up: the next ring position to consider."""
    blocked_since: float | None = None
    last_t: float = 0.0
    sent_extra: int = 0
    bytes_extra: int = 0
    base_frames: int = 0
    base_bytes: int = 0
    dropped: int = 0
    episodes: int = 0
    told: int = 0
    """The source state changes this subscriber was told of (its hello, status messages)."""
    paced: bool = False
    """Catching up, stopped by the hub's catch-up budget: its publisher is asked to go on
    (``request_catch_up``) after the next frame."""

    @property
    def sent(self) -> int:
        if self.state is LIVE:
            return self.sent_extra + self.group.frames - self.base_frames
        return self.sent_extra

    @property
    def bytes_sent(self) -> int:
        if self.state is LIVE:
            return self.bytes_extra + self.group.bytes - self.base_bytes
        return self.bytes_extra


@dataclass(slots=True)
class Held:
    """A group's frames held back by :meth:`Hub.batch`, to be written as one."""

    cum0: int
    """The gate count of the last frame the group's up-to-date subscribers had."""
    cum: int = 0
    """The gate count of the newest held frame."""
    shed: int = 0
    entries: list[Entry] = field(default_factory=list)
    parts: list[bytes] = field(default_factory=list)


class Group:
    """Subscribers that receive the same bytes: one variant, one framing, one gate."""

    def __init__(
        self, key: object, variant: Variant, vid: int, framing: Framing, gate: Gate
    ) -> None:
        self.key = key
        self.variant = variant
        self.vid = vid
        self.fmt = variant[0]
        self.framing = framing
        self.gate = gate
        self.clean: list[Subscriber] = []
        self.dirty: list[Subscriber] = []
        self.behind: list[Subscriber] = []
        self.frames = 0
        self.bytes = 0
        self.last_len = 0
        self.last_count = 0
        """Bytes and frames of the last write (more than one frame when held)."""
        self.held: Held | None = None
        self.render_failed = False
        self.shed = 0
        """Frames this group's gate passed but the hub did not deliver live because a
        newer frame came with them: reported as ``dropped`` with the next one written."""
        self.epoch = [0]
        """Changes of ``clean`` and of its subscribers' direct paths (each path counts
        its own in this cell): ``plan`` is current while the count is what it was."""
        self.plan: DirectPlan[Subscriber] | None = None

    def touch(self) -> None:
        """``clean`` changed: the next frame plans its direct writes afresh (the old plan
        is let go now: it lists subscribers that may have left, and they refer to this
        group, a cycle the garbage collector would have to find)."""
        self.epoch[0] += 1
        self.plan = None

    def __len__(self) -> int:
        return len(self.clean) + len(self.dirty) + len(self.behind)


def enter(rec: Subscriber, state: SubscriberState) -> None:
    """``rec`` (in no list of its group now) becomes ``state`` and joins its list."""
    if state not in _ALLOWED[rec.state]:
        raise TransitionError(f"subscriber {rec.id}: {rec.state} -> {state}")
    group = rec.group
    rec.state = state
    if state is LIVE:
        rec.base_frames = group.frames
        rec.base_bytes = group.bytes
        group.clean.append(rec)
        group.touch()
        if rec.direct is not None:
            rec.direct.cell = group.epoch
    elif state is SKIPPING:
        group.dirty.append(rec)
    elif state is CATCHING_UP:
        group.behind.append(rec)


def leave(rec: Subscriber) -> None:
    """Take ``rec`` out of its state's list (a live one's counters folded as of now)."""
    group = rec.group
    if rec.state is LIVE:
        rec.sent_extra = rec.sent
        rec.bytes_extra = rec.bytes_sent
        if rec in group.clean:
            group.clean.remove(rec)
            group.touch()
    elif rec.state is SKIPPING:
        if rec in group.dirty:
            group.dirty.remove(rec)
    elif rec.state is CATCHING_UP and rec in group.behind:
        group.behind.remove(rec)


def move(rec: Subscriber, state: SubscriberState) -> None:
    """From its state to ``state``, through the table."""
    if state not in _ALLOWED[rec.state]:
        raise TransitionError(f"subscriber {rec.id}: {rec.state} -> {state}")
    leave(rec)
    enter(rec, state)


def close(rec: Subscriber) -> None:
    leave(rec)
    rec.state = CLOSED


def drop_from_live(group: Group, recs: Iterable[Subscriber]) -> None:
    """Take ``recs`` out of ``clean`` at once (the write path, for those that missed a
    write: their counters are folded by the caller as of the write before), still
    ``live`` until :func:`enter` moves each on."""
    out = list(recs)
    if not out:
        return
    group.touch()
    if len(out) > 8:  # many at once: one pass over the list, not one each
        gone = {id(rec) for rec in out}
        group.clean[:] = [rec for rec in group.clean if id(rec) not in gone]
    else:
        for rec in out:
            group.clean.remove(rec)
