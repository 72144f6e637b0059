"""The nats source's message handling without a server: what reaches the sink, what is
counted, what is skipped (a fake clock drives the lag bound)."""

from __future__ import annotations

import logging
from typing import Any

import pytest

import relay.sources.nats as nats_source
from relay.protocol import relayed
from relay.protocol.binary import encode_frame
from relay.sources.base import SourceState
from relay.sources.factory import source_from_url
from relay.sources.nats import NatsSource

from .test_envelope import make_frame


class Sink:
    def __init__(self) -> None:
        self.frames: list[tuple[int, int, float, str]] = []
        self.states: list[tuple[SourceState, str]] = []

    def publish(self, frame: Any, raw: bytes, t: float, wire: str, seq: int | None = None) -> None:
        assert seq is not None
        self.frames.append((frame.avatar, seq, t, wire))

    def set_source_state(self, state: SourceState, detail: str = "") -> None:
        self.states.append((state, detail))

    def bytes_discarded(self, count: int, reason: str) -> None:
        raise AssertionError("a relayed stream never discards bytes")


class Clock:
    def __init__(self) -> None:
        self.now = 1_000_000.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def clock(monkeypatch: pytest.MonkeyPatch) -> Clock:
    c = Clock()
    monkeypatch.setattr(nats_source.time, "time", c)
    return c


def source(url: str = "nats://127.0.0.1:4222/relay.s") -> tuple[NatsSource, Sink]:
    s = source_from_url(url)
    assert isinstance(s, NatsSource)
    sink = Sink()
    s._sink = sink
    return s, sink


def envelope(seq: int, t: float, avatar: int = 0) -> bytes:
    frame = make_frame(avatar=avatar, index=seq)
    return relayed.encode_entry(frame, encode_frame(frame), t, seq, "binary")


def test_frames_reach_the_sink_with_their_stamps_and_gaps_are_counted(clock: Clock) -> None:
    s, sink = source()
    for seq in (10, 11, 12, 15, 16):
        clock.now += 1 / 120
        s.handle("relay.s.0.calc", envelope(seq, clock.now - 0.001))
    s.handle("relay.s.1.calc", envelope(3, clock.now, avatar=1))
    assert [f[:2] for f in sink.frames] == [(0, 10), (0, 11), (0, 12), (0, 15), (0, 16), (1, 3)]
    assert sink.frames[0][2] == pytest.approx(1_000_000.0 + 1 / 120 - 0.001)
    assert s.gaps == 2 and s.received == 6 and s.bad_messages == 0


def test_one_avatar_only(clock: Clock) -> None:
    s, sink = source("nats://h:4222/relay.s.1")
    s.handle("relay.s.0.calc", envelope(1, clock.now))
    s.handle("relay.s.1.calc", envelope(1, clock.now, avatar=1))
    assert [f[0] for f in sink.frames] == [1]


def test_late_frames_are_skipped_relative_to_the_recent_fastest(clock: Clock) -> None:
    s, sink = source()
    skew = 7.0  # this host's clock is 7 s ahead: not lateness
    for seq in range(50):
        clock.now += 1 / 120
        s.handle("relay.s.0.calc", envelope(seq, clock.now - skew - 0.002))
    assert len(sink.frames) == 50 and s.late_dropped == 0
    # a stall: the next frames arrive 0.4 s after their stamps
    for seq in range(50, 60):
        s.handle("relay.s.0.calc", envelope(seq, clock.now - skew - 0.4))
    assert s.late_dropped == 10 and len(sink.frames) == 50
    assert s.received == 60
    # caught up: fresh frames pass again
    clock.now += 0.5
    s.handle("relay.s.0.calc", envelope(60, clock.now - skew - 0.002))
    assert len(sink.frames) == 51


def test_max_lag_zero_keeps_late_frames(clock: Clock) -> None:
    s, sink = source("nats://h:4222/relay.s?max_lag=0")
    s.handle("relay.s.0.calc", envelope(1, clock.now))
    s.handle("relay.s.0.calc", envelope(2, clock.now - 3.0))
    assert len(sink.frames) == 2 and s.late_dropped == 0


def test_disagreeing_clocks_are_reported_once(
    clock: Clock, caplog: pytest.LogCaptureFixture
) -> None:
    s, _sink = source()
    with caplog.at_level(logging.WARNING, logger="relay.sources.nats"):
        for seq in range(600):  # 5 s of frames stamped 2 s "in the future"
            clock.now += 1 / 120
            s.handle("relay.s.0.calc", envelope(seq, clock.now + 2.0))
    warnings = [r for r in caplog.records if "clocks differ" in r.getMessage()]
    assert len(warnings) == 1
    assert s.delay_min == pytest.approx(-2.0)
    assert s.statistics()["delay_min_s"] == pytest.approx(-2.0)


def test_status_mirrors_every_state_but_live(clock: Clock) -> None:
    s, sink = source()

    def status(state: str, detail: str, session: str = "a") -> bytes:
        return relayed.encode_status(
            relay="s", session=session, source=state, detail=detail, kind="tcp",
            rate_hz=120.0, t=clock.now, skeleton="axis-neuron",
            export={"orientation": "sensor-global"},
        )  # fmt: skip

    s.handle("relay.s.status", status("live", "frames flowing"))
    s.handle("relay.s.status", status("stale", "no frames for 0.6 s"))
    s.handle("relay.s.status", status("reconnecting", "connect failed"))
    s.handle("relay.s.status", status("ended", "input ended"))
    assert sink.states == [
        (SourceState.STALE, "ingest relay s: no frames for 0.6 s"),
        (SourceState.RECONNECTING, "ingest relay s: connect failed"),
        (SourceState.ENDED, "ingest relay s: input ended"),
    ]
    assert s.status_received == 4 and s.ingest["kind"] == "tcp"
    # a restarted ingest relay: its seq count starts again without counting a gap
    s.handle("relay.s.0.calc", envelope(500, clock.now))
    s.handle("relay.s.status", status("live", "frames flowing", session="b"))
    s.handle("relay.s.0.calc", envelope(0, clock.now))
    s.handle("relay.s.0.calc", envelope(1, clock.now))
    assert s.gaps == 0


def test_export_mismatch_is_warned(clock: Clock, caplog: pytest.LogCaptureFixture) -> None:
    s, _sink = source("nats://h:4222/relay.s?orientation=bone-local")
    data = relayed.encode_status(
        relay="s", session="a", source="live", detail="", kind="tcp", rate_hz=None,
        t=clock.now, skeleton="axis-neuron", export={"orientation": "sensor-global"},
    )  # fmt: skip
    with caplog.at_level(logging.WARNING, logger="relay.sources.nats"):
        s.handle("relay.s.status", data)
    assert any("export settings differ" in r.getMessage() for r in caplog.records)


def test_garbage_is_counted_by_reason(clock: Clock) -> None:
    s, sink = source()
    s.handle("relay.s.0.calc", b"junk")
    s.handle("relay.s.0.calc", b"RLYF" + bytes(40))
    s.handle("relay.s.status", b"{")
    s.handle("relay.s.other", envelope(1, clock.now))
    assert s.bad_messages == 4 and sum(s.bad_reasons.values()) == 4
    assert not sink.frames and not sink.states
    s.handle("relay.s.0.calc", envelope(1, clock.now))
    assert len(sink.frames) == 1
