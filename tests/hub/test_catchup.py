"""Catching up from the ring: sequential subscribers that fell behind, prerolls."""

from __future__ import annotations

import pytest

from relay.hub import Hub
from relay.ring import Ring
from tests.hub.frames import Clock, MemorySink, frame_messages, hub_at, publish_at


def test_sequential_keeps_every_frame_in_order_when_it_catches_up() -> None:
    hub, clock = hub_at(frames=16)
    sink = MemorySink()
    hub.subscribe(hub.parse("policy=sequential"), sink)
    for i in range(5):
        publish_at(hub, clock, i)
    sink.writable = False
    for i in range(5, 12):  # 7 frames while blocked: the ring (16) still holds them
        publish_at(hub, clock, i)
    sink.writable = True
    for i in range(12, 15):
        publish_at(hub, clock, i)
    got = frame_messages(sink)
    assert [m["seq"] for m in got] == list(range(15))
    assert all(m["dropped"] == 0 for m in got)


def test_sequential_counts_what_the_ring_overwrote() -> None:
    hub, clock = hub_at(frames=8)
    sink = MemorySink(catches_up=True)
    h = hub.subscribe(hub.parse("policy=sequential"), sink)
    publish_at(hub, clock, 0)
    sink.writable = False
    for i in range(1, 21):
        publish_at(hub, clock, i)
    assert sink.catch_up_requests == 1  # asked its publisher once, not once per frame
    assert [m["seq"] for m in frame_messages(sink)] == [0]
    sink.writable = True
    assert hub.catch_up(h) is True
    got = frame_messages(sink)
    seqs = [m["seq"] for m in got]
    # the ring holds positions 13-20: frames 1-12 are gone and said so
    assert seqs == [0, *range(13, 21)]
    assert got[1]["dropped"] == 12
    assert sum(m["dropped"] for m in got) == 12
    publish_at(hub, clock, 21)
    assert frame_messages(sink)[-1]["seq"] == 21
    assert hub.subscriber_statistics(h).dropped == 12


def test_sequential_catch_up_stops_when_the_transport_fills_again() -> None:
    hub, clock = hub_at(frames=32)
    sink = MemorySink(catches_up=True)
    h = hub.subscribe(hub.parse("policy=sequential"), sink)
    sink.writable = False
    for i in range(10):
        publish_at(hub, clock, i)
    sink.writable = True
    assert hub.catch_up(h, limit=4) is False
    assert [m["seq"] for m in frame_messages(sink)] == [0, 1, 2, 3]
    assert hub.catch_up(h) is True
    assert [m["seq"] for m in frame_messages(sink)] == list(range(10))


def test_preroll_sends_recent_frames_first() -> None:
    hub, clock = hub_at(frames=64)
    for i in range(10):
        publish_at(hub, clock, i)
    for policy in ("latest", "sequential"):
        sink = MemorySink()
        hub.subscribe(hub.parse(f"preroll=4&policy={policy}"), sink)
        assert [m["seq"] for m in frame_messages(sink)] == [6, 7, 8, 9]
    publish_at(hub, clock, 10)
    for rec in hub.subscribers():
        assert [m["seq"] for m in frame_messages(rec.sink)][-1] == 10  # type: ignore[arg-type]


def test_preroll_of_one_avatar() -> None:
    hub, clock = hub_at(frames=64)
    for i in range(10):
        publish_at(hub, clock, i, avatar=i % 2)
    sink = MemorySink()
    hub.subscribe(hub.parse("preroll=2&avatar=1"), sink)
    publish_at(hub, clock, 10, avatar=0)
    publish_at(hub, clock, 11, avatar=1)
    got = frame_messages(sink)
    assert [(m["avatar"], m["seq"]) for m in got] == [(1, 3), (1, 4), (1, 5)]


class Ticks:
    """A perf clock that moves ``step`` seconds each time it is read: every catch-up
    write costs that much of the budget."""

    def __init__(self, step: float = 0.001) -> None:
        self.t = 0.0
        self.step = step

    def __call__(self) -> float:
        self.t += self.step
        return self.t


def test_after_a_frame_only_the_first_paced_joiners_go_on_in_the_order_they_came() -> None:
    from relay.hub.catchup import RESUME_PER_FRAME

    clock = Clock()
    hub = Hub(Ring(max_frames=64), clock=clock, catch_up_budget=0.002, perf=Ticks())
    for i in range(40):
        publish_at(hub, clock, i)
    sinks = [MemorySink(catches_up=True) for _ in range(30)]
    handles = [hub.subscribe(hub.parse("preroll=32"), sink) for sink in sinks]
    for handle in handles:  # each joiner's publisher starts its catch-up
        hub.catch_up(handle)
    assert hub.catchup.statistics().waiting == 30  # the budget ran out: all wait
    asked = [s.catch_up_requests for s in sinks]
    publish_at(hub, clock, 40)
    now_asked = [s.catch_up_requests - a for s, a in zip(sinks, asked, strict=True)]
    # not all 30 woken for a budget that serves one or two: the first few paced
    assert sum(now_asked) == RESUME_PER_FRAME
    first_paced = sorted(range(30), key=lambda k: handles[k].id)[:RESUME_PER_FRAME]
    assert [k for k in range(30) if now_asked[k]] == sorted(first_paced)


def test_paced_joiners_are_each_served_to_their_end_before_later_ones() -> None:
    clock = Clock()
    hub = Hub(Ring(max_frames=64), clock=clock, catch_up_budget=0.002, perf=Ticks(0.0002))
    for i in range(40):
        publish_at(hub, clock, i)
    sinks = [MemorySink(catches_up=True) for _ in range(6)]
    handles = [hub.subscribe(hub.parse("preroll=16"), sink) for sink in sinks]
    finished = [k for k, handle in enumerate(handles) if hub.catch_up(handle)]
    assert len(finished) < 6  # the budget held some back
    seen = [s.catch_up_requests for s in sinks]
    for i in range(41, 400):
        publish_at(hub, clock, i)
        for k, (sink, handle) in enumerate(zip(sinks, handles, strict=True)):
            if sink.catch_up_requests > seen[k]:  # its publisher was asked to go on
                seen[k] = sink.catch_up_requests
                if hub.catch_up(handle):
                    finished.append(k)
        if len(finished) == 6:
            break
    assert len(finished) == 6
    assert finished == sorted(finished, key=lambda k: handles[k].id)  # first come, first done
    for sink in sinks:  # every joiner got its whole preroll, in order
        seqs = [m["seq"] for m in frame_messages(sink)]
        assert seqs[:16] == sorted(seqs[:16]) and len(seqs) >= 16


def _joiner_encodes(hub: Hub, preroll: int) -> int:
    """The json renders one joiner's preroll cost the hub."""
    before = hub.variants.encodes["json"]
    sink = MemorySink()
    hub.subscribe(hub.parse(f"preroll={preroll}"), sink)
    assert len(frame_messages(sink)) == preroll  # its whole preroll, at once
    return hub.variants.encodes["json"] - before


def test_joiners_one_after_another_share_the_renders_of_their_preroll() -> None:
    clock = Clock()
    hub = Hub(Ring(max_frames=512), clock=clock, perf=Ticks(0.0))
    for i in range(400):
        publish_at(hub, clock, i)
    assert _joiner_encodes(hub, 300) == 300  # none of them rendered yet
    # the next joiners of the contract walk the same stretch of the ring: no new render
    assert _joiner_encodes(hub, 300) == 0
    assert _joiner_encodes(hub, 250) == 0


def test_renders_kept_for_joiners_are_bounded_in_bytes(monkeypatch: pytest.MonkeyPatch) -> None:
    from relay.hub import variants

    clock = Clock()
    hub = Hub(Ring(max_frames=512), clock=clock, perf=Ticks(0.0))
    for i in range(400):
        publish_at(hub, clock, i)
    _joiner_encodes(hub, 1)
    one = hub.ring.get(hub.ring.next_position - 1)
    assert one is not None
    bound = 20 * one.cache.size()  # the renders of about 20 entries
    monkeypatch.setattr(variants, "OLD_RENDER_BYTES", bound)
    assert _joiner_encodes(hub, 300) == 299  # the newest was rendered for the first
    kept = [e for p in range(100, 400) if (e := hub.ring.get(p)) is not None and e.cache.kept]
    assert 10 <= len(kept) <= 21
    assert hub.variants.old_bytes == sum(e.cache.size() for e in kept) <= bound
    # the oldest were let go, their renders too; the newest stay for the next joiner
    assert all(e.position >= 400 - 32 - 21 for e in kept)
    let_go = hub.ring.get(100)
    assert let_go is not None and let_go.cache.size() == 0 and not let_go.cache.kept
    assert 0 < _joiner_encodes(hub, 300) < 300


class SlowCheckSink(MemorySink):
    """A sink whose writability check takes ``step`` of the perf clock each time."""

    def __init__(self, perf: Ticks, step: float) -> None:
        super().__init__()
        self.perf, self.step = perf, step

    def can_write(self) -> bool:
        self.perf.t += self.step
        return super().can_write()


def test_the_budget_pays_for_the_whole_walk_not_only_the_render() -> None:
    clock, perf = Clock(), Ticks(0.0)
    hub = Hub(Ring(max_frames=64), clock=clock, catch_up_budget=0.002, perf=perf)
    for i in range(40):
        publish_at(hub, clock, i)
    sink = SlowCheckSink(perf, 0.0005)  # renders and writes free, the checks are not
    hub.subscribe(hub.parse("preroll=32"), sink)
    # 10 ms of budget at the start (the cap), 0.5 ms a frame: about 20 frames, not 32
    assert 18 <= len(frame_messages(sink)) <= 21
    assert hub.catchup.statistics().waiting == 1


def test_renders_kept_for_joiners_go_with_the_frames_the_ring_lets_go() -> None:
    clock = Clock()
    hub = Hub(Ring(max_frames=128), clock=clock, perf=Ticks(0.0))
    for i in range(128):
        publish_at(hub, clock, i)
    assert _joiner_encodes(hub, 100) == 100
    kept = [e for p in range(128) if (e := hub.ring.get(p)) is not None and e.cache.kept]
    assert len(kept) > 50 and hub.variants.old_bytes > 0
    for i in range(128, 128 + 64):  # half the ring: the older half of the kept ones go
        publish_at(hub, clock, i)
    assert all(e.cache.size() == 0 for e in kept if e.position < 64)
    assert any(e.cache.kept for e in kept if e.position >= 64)
    for i in range(192, 320):  # the rest of them
        publish_at(hub, clock, i)
    assert hub.variants.old_bytes == 0
    assert all(e.cache.size() == 0 and not e.cache.kept for e in kept)


def test_renders_kept_for_a_joiner_from_further_back_go_when_the_ring_lets_them_go() -> None:
    clock = Clock()
    hub = Hub(Ring(max_frames=128), clock=clock, perf=Ticks(0.0))
    for i in range(128):
        publish_at(hub, clock, i)
    window = hub.variants.cache_frames
    near = 128 - window - 30
    _joiner_encodes(hub, 128 - near)  # keeps the renders of positions near..
    _joiner_encodes(hub, 120)  # from further back: keeps older ones, after those
    kept = [e for p in range(128) if (e := hub.ring.get(p)) is not None and e.cache.kept]
    assert min(e.position for e in kept) < near // 2 < near <= max(e.position for e in kept)
    for i in range(128, 128 + near):  # the ring lets go of every position below near
        publish_at(hub, clock, i)
    assert all(e.cache.size() == 0 and not e.cache.kept for e in kept if e.position < near)
    assert all(e.cache.kept for e in kept if e.position >= near)
    assert hub.variants.old_bytes == sum(e.cache.kept_bytes for e in kept)
